"""Neural models of the pipeline, one module each (imported explicitly, nothing eager here).

- :mod:`hapticguide.models.vae`: the per-fold convolutional depth VAE (``DepthVAE``).
- :mod:`hapticguide.models.vae_training`: its seeded training loop (``fit_vae``).
- :mod:`hapticguide.models.gru`: the paper's residual two-layer GRU.
"""

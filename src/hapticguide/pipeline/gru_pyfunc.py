"""The MLflow model the train stage logs for each (fold, seed): code and weights, no pickle.

MLflow "models from code": this file is logged as the model's code next to the run's
checkpoint (artifact ``checkpoint``). Loading the model (``mlflow.pyfunc.load_model``)
runs this file, which anyone can read in the run's artifacts, and opens the checkpoint with
``torch.load(weights_only=True)``; nothing is unpickled, so a model from a shared tracking
server cannot execute code hidden in a pickle. :meth:`hapticguide.serving.predictor.Predictor.load`
takes the same URI (``runs:/<run_id>/model``) and uses the checkpoint directly.

``predict`` has the interface of :class:`hapticguide.models.gru.PackedGRU`: input
``(B, obs + pred, n_robot + n_state)`` float32, normalized R on every tick and the
normalized state on the observed ticks; output ``(B, pred, n_state)``.
"""

from __future__ import annotations

from typing import Any

import mlflow.pyfunc
import numpy as np
from mlflow.models import set_model

ARTIFACT = "checkpoint"


class GRUCheckpointModel(mlflow.pyfunc.PythonModel):
    """A hapticguide GRU checkpoint served through MLflow's pyfunc interface."""

    # MLflow reads type hints of ``predict`` as the input schema (only list[...] types) and
    # warns when they are missing; the signature logged with the model is the schema here.
    # MLflow's own flag (set by its ChatModel) turns that inspection off; were it dropped,
    # the warning would return, nothing else.
    _skip_type_hint_validation = True

    def load_context(self, context: Any) -> None:
        from hapticguide.models.gru import PackedGRU, load_gru

        net, config, _ = load_gru(context.artifacts[ARTIFACT])
        self.packed = PackedGRU(net, config.obs_steps, config.pred_steps).eval()

    def predict(self, context, model_input, params=None):
        import torch

        with torch.inference_mode():
            x = torch.as_tensor(np.asarray(model_input, dtype=np.float32))
            return self.packed(x).numpy()


set_model(GRUCheckpointModel())

"""The model registry a robot loads from: one registered model per GRU variant, alias
``champion`` (docs/tracking.md, "Model registry").

``hapticguide register`` registers, for each variant, the model of the current
``train@<protocol>-<variant>`` parent (the one whose ``content_key`` is this workspace's params and
inputs as they are now, as the report finds it) whose kept epoch has the lowest validation
loss among that parent's (fold, seed) runs. One model, because a robot serves one; chosen
on validation windows, because the test windows must select nothing. The version's tags
name the run's protocol, fold, seed, parent and DVC experiment.

Registering again after a rerun adds a version and moves the alias to it: the older
versions stay, so the registry is the history of what the robot was given. Registering the
same run twice adds nothing.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from hapticguide import registry
from hapticguide.config import Params
from hapticguide.pipeline import tracking
from hapticguide.pipeline.stage_identity import train_stage

ALIAS = "champion"
#: registered model name of a variant (its file name, R / RH / RD / RHD: no "+")
NAME_PREFIX = "hapticguide-"
#: version tags copied from the selected fold run
RUN_TAGS = ("protocol", "modality", "fold", "seed", "mlflow.parentRunId", "dvc_exp_name",
            "git_commit", "content_key")


@dataclass(frozen=True)
class Registered:
    """One variant's registered model after :func:`register_champions`."""

    name: str
    version: str
    run_id: str
    best_val_loss: float
    new: bool  # a version was added (else the run was registered already)

    @property
    def uri(self) -> str:
        return f"models:/{self.name}@{ALIAS}"


def model_name(modality: str) -> str:
    return f"{NAME_PREFIX}{modality}"


def _selected_run(client, exp_id: str, protocol: str, modality: str, content_key: str):
    """The finished fold run of the current parent with the lowest ``best_val_loss``."""
    where = (f"tags.kind = '{tracking.GRU_KIND}' and tags.protocol = '{protocol}' and "
             f"tags.modality = '{registry.label(modality)}' and tags.content_key = '{content_key}'")
    parents = client.search_runs([exp_id], f"tags.role = 'parent' and {where}",
                                 order_by=["attributes.start_time DESC"], max_results=1)
    if not parents:
        raise ValueError(f"no {tracking.tracking_uri()} parent run of "
                         f"{train_stage(protocol, modality)} matches this workspace's params "
                         "and inputs: run dvc repro (or dvc pull) first")
    parent = parents[0].info.run_id
    runs = client.search_runs(
        [exp_id], f"tags.role = 'fold' and tags.mlflow.parentRunId = '{parent}' and "
                  "attributes.status = 'FINISHED' and metrics.best_val_loss >= 0",
        order_by=["metrics.best_val_loss ASC", "attributes.start_time DESC"], max_results=1)
    if not runs:
        raise ValueError(f"parent run {parent} of {train_stage(protocol, modality)} on "
                         f"{tracking.tracking_uri()} has no finished fold run with a model")
    return runs[0]


def register_champions(params: Params, protocol: str = "seen",
                       modalities: Sequence[str] | None = None) -> list[Registered]:
    """Register each variant's selected model and point its ``champion`` alias at it."""
    import mlflow

    variants = list(modalities or params.train.modalities)
    unknown = [m for m in variants if m not in params.train.modalities]
    if unknown:
        raise ValueError(f"variants {unknown} are not in train.modalities "
                         f"{params.train.modalities}")
    exp_id = tracking.setup()
    client = tracking.MlflowClient()
    out = []
    for modality in variants:
        content_key = tracking.identity(train_stage(protocol, modality), params).content_key
        run = _selected_run(client, exp_id, protocol, modality, content_key)
        name = model_name(modality)
        known = client.search_model_versions(f"name = '{name}' and run_id = "
                                             f"'{run.info.run_id}'")
        if known:
            version = known[0]
        else:
            tags = {k: run.data.tags[k] for k in RUN_TAGS if k in run.data.tags}
            version = mlflow.register_model(
                f"runs:/{run.info.run_id}/model", name,
                tags={**tags, "best_val_loss": str(run.data.metrics["best_val_loss"])})
        client.set_registered_model_alias(name, ALIAS, version.version)
        out.append(Registered(name, str(version.version), run.info.run_id,
                              run.data.metrics["best_val_loss"], not known))
    return out

"""Training the affordance CNNs, and loading what training wrote.

Entry points: :func:`train` (``afford train``) and :func:`load_run` (evaluation's way in). The loop is
in :mod:`afford.train.loop`, the run-folder and checkpoint format in :mod:`afford.train.run`, the
augmentations in :mod:`afford.train.augment`, the config in :mod:`afford.train.config`.
"""

from afford.train.config import AUGMENT_MODES, TrainConfig
from afford.train.loop import TrainResult, train
from afford.train.run import (
    Run,
    TaskEnsemble,
    check_compatible,
    check_run_dir,
    load_checkpoint,
    load_run,
)

__all__ = [
    "AUGMENT_MODES",
    "Run",
    "TaskEnsemble",
    "TrainConfig",
    "TrainResult",
    "check_compatible",
    "check_run_dir",
    "load_checkpoint",
    "load_run",
    "train",
]

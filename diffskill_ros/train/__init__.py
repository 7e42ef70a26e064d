"""Offline training of DiffSkill's models (``python -m diffskill_ros.train --help``).

Stage 1 trains the RGB-D VAE and freezes it; stage 2 trains the per-tool policies, feasibility
predictors and the reward predictor jointly on cached latents; the BC baseline trains separately.
"""

from diffskill_ros.train.bench import bench_train
from diffskill_ros.train.config import TrainConfig

__all__ = ["TrainConfig", "bench_train", "train_run"]


def train_run(*args, **kwargs):  # noqa: D103 - thin lazy wrapper, see diffskill_ros.train.run.train_run
    from diffskill_ros.train.run import train_run as _train_run

    return _train_run(*args, **kwargs)


train_run.__doc__ = "Lazy alias of :func:`diffskill_ros.train.run.train_run`."

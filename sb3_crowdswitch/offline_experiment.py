"""rl_zoo3's ``ExperimentManager`` for offline AWAC: the recipe's ``dataset:`` block, one env, model files.

Used by ``python -m sb3_crowdswitch.zoo train`` (:mod:`sb3_crowdswitch.zoo`), which needs rl_zoo3 (the ``[zoo]``
extra).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable
from typing import Any

import rl_zoo3.utils
from rl_zoo3.exp_manager import ExperimentManager

from sb3_crowdswitch.awac import AWAC
from sb3_crowdswitch.model_files import SUFFIX, save_model
from sb3_crowdswitch.online_models import ALGORITHMS as ONLINE_ALGORITHMS
from sb3_crowdswitch.online_models import save_online_model
from sb3_crowdswitch.training import recipe_dataset


class OfflineExperimentManager(ExperimentManager):
    """rl_zoo3's ``ExperimentManager`` that understands offline AWAC and our recipe's ``dataset:`` block.

    - ``dataset: {n_episodes, behavior, seed[, dataset_id]}`` is resolved after rl_zoo3 merged the conf file
      and ``-params`` overrides: the Minari dataset is built (or reused when it is already local) and the model
      gets ``dataset=<dataset id>``; the saved ``config.yml`` records that id. A string (an id or a path) is
      passed through unchanged.
    - Offline runs refuse ``normalize`` and run with one env (see the module docstring).
    - ``-i/--trained-agent`` continues on the conf's dataset (``load_dataset``), not only the one saved in the zip.

    Online AWAC (``offline: False``; a ``dataset`` is optional and resolved the same way, as the start of its
    replay buffer) and any other algorithm otherwise get rl_zoo3's behaviour unchanged.
    """

    def _is_awac(self) -> bool:
        algo = rl_zoo3.utils.ALGOS[self.algo]
        return isinstance(algo, type) and issubclass(algo, AWAC)

    def _is_offline(self, hyperparams: dict[str, Any]) -> bool:
        return self._is_awac() and bool(hyperparams.get("offline", True))

    def read_hyperparameters(self) -> tuple[dict[str, Any], dict[str, Any]]:
        hyperparams, saved_hyperparams = super().read_hyperparameters()
        if not self._is_awac():
            return hyperparams, saved_hyperparams
        spec = hyperparams.get("dataset")
        if spec is None and not self._is_offline(hyperparams):
            return hyperparams, saved_hyperparams  # online AWAC from scratch
        if spec is None:
            raise ValueError(
                f"offline {self.algo} needs a dataset: add a `dataset:` entry for {self.env_name.gym_id} to "
                f"{self.config} (a recipe block {{n_episodes, behavior, seed}}, a Minari dataset id or a path), "
                'or pass -params dataset:"dict(n_episodes=200)"'
            )
        if isinstance(spec, dict):
            dataset = recipe_dataset(self.env_name.gym_id, spec, progress=self.show_progress)
            spec = dataset.spec.dataset_id
            if self.verbose > 0:
                print(
                    f"Offline dataset: {spec} ({dataset.total_episodes} episodes, {dataset.total_steps} steps)"
                )
        hyperparams["dataset"] = saved_hyperparams["dataset"] = spec
        return hyperparams, saved_hyperparams

    def _preprocess_hyperparams(
        self, hyperparams: dict[str, Any]
    ) -> tuple[dict[str, Any], Callable | None, list, Callable | None]:
        offline = self._is_offline(hyperparams)
        processed = super()._preprocess_hyperparams(hyperparams)
        if offline:
            if self.normalize:
                raise ValueError(
                    "normalize is not supported for offline training: VecNormalize statistics are updated by "
                    "env steps, which offline training never takes, so observations would be clipped by "
                    "unfitted statistics. Normalise inside the features extractor instead."
                )
            if self.n_envs != 1:
                warnings.warn(
                    f"n_envs={self.n_envs} ignored: offline training never steps the env; using 1",
                    stacklevel=1,
                )
                self.n_envs = 1
        return processed

    def save_trained_model(self, model: Any) -> None:
        """rl_zoo3's zip, plus the same model as a model file beside it (loads without unpickling): AWAC's
        :mod:`~sb3_crowdswitch.model_files` format, PPO / SAC / TQC :mod:`~sb3_crowdswitch.online_models`."""
        super().save_trained_model(model)
        path = os.path.join(self.save_path, f"{self.env_name}{SUFFIX}")
        if self._is_awac():
            save_model(model, path)
        elif self.algo in ONLINE_ALGORITHMS:
            save_online_model(model, path, env_id=self.env_name.gym_id)

    def _load_pretrained_agent(self, hyperparams: dict[str, Any], env: Any) -> Any:
        # AWAC.load(**kwargs) would only set a `dataset` attribute: load the conf's dataset explicitly
        dataset = hyperparams.pop("dataset", None) if self._is_awac() else None
        model = super()._load_pretrained_agent(hyperparams, env)
        if dataset is not None:
            model.load_dataset(dataset)
        return model

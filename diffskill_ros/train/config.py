"""Training hyperparameters (one frozen dataclass; the CLI builds it from flags)."""

from __future__ import annotations

from dataclasses import dataclass

STAGES = ("vae", "skills", "bc", "all")


def check_weight_decay(name: str, value: float) -> None:
    """Raise ValueError unless ``value`` is a finite number >= 0 (NaN fails too)."""
    if not 0.0 <= value < float("inf"):
        raise ValueError(f"{name} must be a finite number >= 0, got {value}")


@dataclass(frozen=True)
class TrainConfig:
    """Offline training of a task's models (reference section 4 numbers unless noted).

    Args:
        stage: 'vae' (stage 1), 'skills' (stage 2: policies + feasibility + reward, needs a
            trained VAE in the run dir), 'bc' (the BC baseline) or 'all' (vae, skills, bc).
        seed: seeds torch and numpy (same seed + data + threads = same run).
        split_seed: seed of the 90/10 split by trajectory (reference 42).
        val_fraction: held-out fraction of trajectories per tool.
        vae_epochs: stage-1 epochs over all training frames + goal images.
        skill_epochs: stage-2 epochs; one epoch = (training transitions per tool / batch_size) steps.
        bc_epochs: BC epochs; one epoch = (all training transitions / batch_size) steps.
        vae_batch_size: VAE batch.
        vae_init: a run directory (or bundle) whose VAE weights stage 1 starts from instead of a
            fresh initialisation (a warm start, not in the reference): after demos are added to a
            dataset, a few epochs from the VAE of the smaller set instead of all of them from
            scratch. Its VAE architecture must be this run's (the KL weight may differ). None = fresh.
        vae_beta: the VAE's KL weight (reference 1). Lower it where the dough is a small part of
            the image: at 1, CutRearrange's VAE kept 2.4 nats and encoded only the tools (latent
            spread across scenes 0.002-0.06 per dimension; its reconstructions lost the pieces).
        batch_size: per-tool policy batch, and the number of feasibility positives and reward
            samples per step (reference 256).
        lr: Adam learning rate (1e-3).
        hindsight_p: probability of relabelling a policy goal (0.5).
        n_buffer_neg: feasibility negatives from other trajectories per tool and step
            (reference script 2048; smaller default for CPU).
        n_random_neg: feasibility negatives from N(0, I) latent pairs per tool and step (or the
            latent prior, ``neg_latent_prior``).
        feas_after_reset_p: share of feasibility pair endpoints (positives and buffer negatives)
            that are a demo's observation after its tool reset instead of one of its frames (not
            in the reference; ``train.sampling.sample_feasibility_batch``). A plan's subgoal is
            then judged by the state the next skill starts from. 0 = the reference's pairs.
        n_cross_tool_neg: feasibility negatives per tool and step that are another tool's
            transitions (``train.sampling.sample_cross_tool_negatives``; not in the reference;
            only for tasks whose tools have separate roles). 0 = none.
        n_mined_neg: feasibility negatives per tool and step mined by the planner's optimiser
            (``train.mined``: Adam on the latents against the current head, from N(0, I), in the
            planner's ball ``PlannerConfig.max_sq_norm``); not in the reference. 0 = none.
        mined_steps: Adam steps per mined batch.
        mined_lr: their step size (the planner's 0.5).
        neg_latent_prior: where the random and mined negatives are drawn, to match the planner's
            ``PlannerConfig.latent_prior``: 'standard' (the reference) z ~ N(0, I) and the ball on
            z; 'data' z = m + s * u with u ~ N(0, I) and the ball on u, where m, s are the run's
            :class:`~diffskill_ros.models.latent_prior.LatentPrior` (``latent_prior.json``). A VAE
            trained with a low KL weight has its data far outside N(0, I) (CutRearrange at beta
            0.02: median ||z||^2 = 21 against the ball's 8), so 'standard' negatives miss much of
            where a 'data' planner searches. Measured worse there all the same (docs/RESULTS.md,
            session 23): inside the data's region the miner also finds real transitions, and the
            heads lose their positives.
        latent_noise: std of the N(0, std^2) noise on cached latents (0.01).
        goal_recon_p: probability that a policy's training goal is replaced by its VAE
            reconstruction decode(encode(goal)) (not in the reference). At planning time the
            policies see decoded subgoals, which are blurrier than the sharp goals of the demos;
            training on both closes that gap. 0 trains on the demos' images only.
        reward_relabel_p: fraction of each reward batch drawn from the relabelled-goal bank
            (``train.reward_bank``: demo frames paired with other trajectories' goals, their
            Sinkhorn distance recomputed from the stored particles; not in the reference, which
            trains on each frame's own goal only). 0 = the reference's targets only.
        reward_bank_pairs: pairs in the training bank (~70 ms of Sinkhorn each on one thread;
            computed once per run and cached in the run directory).
        reward_bank_val_pairs: pairs in the held-out bank (metric ``reward_rmse_relabelled``,
            reported whenever the data holds particles, whatever ``reward_relabel_p``).
        w_action, w_done, w_feasibility, w_reward: loss weights (1, 1, 10, 1).
        head_hidden: feasibility / reward MLP sizes (reference 3 x 1024).
        policy_strides: strides of the policy's four 3 x 3 convs (reference 2, 1, 1, 1).
        policy_ensemble: members per skill policy, trained side by side on the same batches
            and averaged at run time (1: the reference's single policy). Shapes only the skills
            stage: a run continued with 'bc' keeps the count its skills were trained with.
        feasibility_ensemble: members per feasibility head, trained side by side on the same
            batches (each on its own loss and best epoch) and averaged as probabilities; the
            planner and the mined negatives see the mean (1: the reference's single head).
        policy_shift: random-shift augmentation of the policies' training images (skill
            policies and BC), pixels per axis (``train.augment.random_shift``: observation and
            goal move together; not in the reference). 0 = off.
        policy_weight_decay: decoupled (AdamW) weight decay on the skill policies' and BC's
            conv and linear weights (``train.optim``; not in the reference). 0 = plain Adam.
        max_trajectories: use only the first n files of the dataset (quick runs).
        skill_by_stage: (initial stage, skill) pairs: a demo whose configuration starts at that
            stage is used only if it is of that skill (the original's CutRearrange rule: knife
            iff the dough is uncut; its generator made only those demos). Demos of other stages
            are all used; () uses every demo.
        num_threads: torch CPU threads.
        tensorboard: also write TensorBoard events when the package is installed.
        progress: show tqdm progress bars.
    """

    stage: str = "all"
    seed: int = 0
    split_seed: int = 42
    val_fraction: float = 0.1
    # 20 epochs left the VAE at the mean scene on a 48-demo LiftSpread set (recon MSE 0.0054, no
    # dough); 100 reconstruct dough and tools (0.0018), ~4 min on this CPU.
    vae_epochs: int = 100
    skill_epochs: int = 30
    bc_epochs: int = 30
    vae_batch_size: int = 64
    vae_beta: float = 1.0
    vae_init: str | None = None
    batch_size: int = 128
    lr: float = 1e-3
    hindsight_p: float = 0.5
    n_buffer_neg: int = 256
    n_random_neg: int = 256
    feas_after_reset_p: float = 0.0
    n_cross_tool_neg: int = 0
    n_mined_neg: int = 0
    mined_steps: int = 20
    mined_lr: float = 0.5
    neg_latent_prior: str = "standard"
    latent_noise: float = 0.01
    goal_recon_p: float = 0.0
    reward_relabel_p: float = 0.0
    reward_bank_pairs: int = 4000
    reward_bank_val_pairs: int = 512
    w_action: float = 1.0
    w_done: float = 1.0
    w_feasibility: float = 10.0
    w_reward: float = 1.0
    head_hidden: tuple[int, ...] = (256, 256, 256)
    policy_strides: tuple[int, ...] = (2, 2, 2, 1)
    policy_ensemble: int = 1
    feasibility_ensemble: int = 1
    policy_shift: int = 0
    policy_weight_decay: float = 0.0
    max_trajectories: int | None = None
    skill_by_stage: tuple[tuple[str, str], ...] = ()
    num_threads: int = 1
    tensorboard: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"stage must be one of {STAGES}, got {self.stage!r}")
        for name in ("vae_epochs", "skill_epochs", "bc_epochs"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        for name in ("vae_batch_size", "batch_size", "num_threads", "policy_ensemble", "feasibility_ensemble"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.n_buffer_neg < 0 or self.n_random_neg < 0 or self.n_buffer_neg + self.n_random_neg == 0:
            raise ValueError("need n_buffer_neg + n_random_neg > 0 (both >= 0)")
        if not self.vae_beta >= 0:
            raise ValueError(f"vae_beta must be >= 0, got {self.vae_beta}")
        if not 0 <= self.policy_shift < 32:
            raise ValueError(f"policy_shift must be in [0, 32) pixels, got {self.policy_shift}")
        check_weight_decay("policy_weight_decay", self.policy_weight_decay)
        if self.n_cross_tool_neg < 0:
            raise ValueError(f"n_cross_tool_neg must be >= 0, got {self.n_cross_tool_neg}")
        if self.n_mined_neg < 0 or self.mined_steps < 1 or self.mined_lr <= 0:
            raise ValueError(f"need n_mined_neg >= 0, mined_steps >= 1, mined_lr > 0; got "
                             f"{self.n_mined_neg}, {self.mined_steps}, {self.mined_lr}")
        if self.neg_latent_prior not in ("standard", "data"):
            raise ValueError(f"neg_latent_prior must be 'standard' or 'data', got {self.neg_latent_prior!r}")
        if self.reward_bank_pairs < 0 or self.reward_bank_val_pairs < 0:
            raise ValueError("reward_bank_pairs and reward_bank_val_pairs must be >= 0")
        if self.reward_relabel_p > 0 and self.reward_bank_pairs == 0:
            raise ValueError("reward_relabel_p > 0 needs reward_bank_pairs > 0")
        for name in ("hindsight_p", "goal_recon_p", "reward_relabel_p", "feas_after_reset_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {getattr(self, name)}")
        if self.lr <= 0 or self.latent_noise < 0:
            raise ValueError(f"need lr > 0 and latent_noise >= 0, got {self.lr}, {self.latent_noise}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")

        if self.vae_init is not None and "vae" not in self.stages():
            raise ValueError(f"vae_init warm-starts the 'vae' stage; stage {self.stage!r} does not train it")

    def stages(self) -> tuple[str, ...]:
        """The stages to run, in order."""
        return ("vae", "skills", "bc") if self.stage == "all" else (self.stage,)

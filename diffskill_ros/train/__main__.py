"""``python -m diffskill_ros.train --data DIR --out RUN_DIR [--stage vae|skills|bc|all]``."""

from __future__ import annotations

import argparse
import json
import sys

from diffskill_ros.train.config import STAGES, TrainConfig


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v)


def build_parser() -> argparse.ArgumentParser:
    """The CLI's argument parser (defaults come from :class:`TrainConfig`)."""
    d = TrainConfig()
    p = argparse.ArgumentParser(
        prog="python -m diffskill_ros.train",
        description="Train DiffSkill's models on a demonstration dataset: stage 1 the RGB-D VAE (then frozen), "
                    "stage 2 per-tool policies + feasibility + reward jointly on cached latents, and the BC "
                    "baseline. Writes safetensors checkpoints, checkpoint.json, metrics.json, log.csv, "
                    "loss_curves.png and vae_grid.png into --out.")
    p.add_argument("--data", required=True, nargs="+", metavar="DATA",
                   help="dataset directory (with manifest.json); several are trained on as one (e.g. the "
                        "stages' demos generated with different optimiser settings)")
    p.add_argument("--out", required=True, help="run directory (created; 'skills'/'bc' continue it)")
    p.add_argument("--stage", choices=STAGES, default=d.stage, help=f"what to train (default {d.stage})")
    p.add_argument("--epochs", type=int, default=None, help="epochs of every stage (overridden by the per-stage flags)")
    p.add_argument("--vae-epochs", type=int, default=None, help=f"stage-1 epochs (default {d.vae_epochs})")
    p.add_argument("--skill-epochs", type=int, default=None, help=f"stage-2 epochs (default {d.skill_epochs})")
    p.add_argument("--bc-epochs", type=int, default=None, help=f"BC epochs (default {d.bc_epochs})")
    p.add_argument("--seed", type=int, default=d.seed, help=f"training seed (default {d.seed})")
    p.add_argument("--split-seed", type=int, default=d.split_seed, help=f"train/val split seed (default {d.split_seed})")
    p.add_argument("--val-fraction", type=float, default=d.val_fraction, help="held-out trajectory fraction")
    p.add_argument("--batch-size", type=int, default=d.batch_size, help=f"per-tool batch (default {d.batch_size})")
    p.add_argument("--vae-batch-size", type=int, default=d.vae_batch_size, help="VAE batch")
    p.add_argument("--vae-beta", type=float, default=d.vae_beta,
                   help=f"the VAE's KL weight (default {d.vae_beta}, the reference's; lower keeps small dough "
                        "in the latents)")
    p.add_argument("--vae-init", default=None, metavar="RUN",
                   help="start the VAE from RUN's VAE weights (a run or bundle with the same VAE architecture), "
                        "e.g. the VAE of a smaller version of this dataset, with fewer --vae-epochs; "
                        "default: a fresh VAE")
    p.add_argument("--lr", type=float, default=d.lr, help=f"Adam learning rate (default {d.lr})")
    p.add_argument("--n-buffer-neg", type=int, default=d.n_buffer_neg, help="feasibility negatives from other demos")
    p.add_argument("--n-random-neg", type=int, default=d.n_random_neg, help="feasibility negatives from N(0, I)")
    p.add_argument("--head-hidden", type=_ints, default=d.head_hidden,
                   help="feasibility/reward MLP sizes, comma separated (reference 1024,1024,1024)")
    p.add_argument("--policy-strides", type=_ints, default=d.policy_strides,
                   help="policy conv strides, comma separated (reference 2,1,1,1)")
    p.add_argument("--policy-ensemble", type=int, default=d.policy_ensemble,
                   help="members per skill policy, trained side by side and averaged at run time; steadies "
                        f"a skill against the training seed's luck (default {d.policy_ensemble}: one policy, the reference's)")
    p.add_argument("--feasibility-ensemble", type=int, default=d.feasibility_ensemble,
                   help="members per feasibility head, trained side by side and averaged (probabilities); steadies "
                        f"the planner's tool-sequence choice against the training seed (default {d.feasibility_ensemble}: one head)")
    p.add_argument("--policy-shift", type=int, default=d.policy_shift,
                   help="random-shift augmentation of the policies' training images (skill policies and BC), "
                        "pixels per axis; observation and goal move together. Hurt LiftSpread's spatula, whose goal "
                        f"is a fixed place in the image (docs/RESULTS.md, session 27; default {d.policy_shift}: off, the reference)")
    p.add_argument("--policy-weight-decay", type=float, default=d.policy_weight_decay,
                   help="decoupled (AdamW) weight decay on the skill policies' and BC's conv and linear weights, "
                        f"a regulariser against overfitting the demos (default {d.policy_weight_decay}: plain Adam, the reference)")
    p.add_argument("--goal-recon-p", type=float, default=d.goal_recon_p,
                   help="probability of training a policy on its goal's VAE reconstruction, as the planner's "
                        f"decoded subgoals look (default {d.goal_recon_p})")
    p.add_argument("--feas-after-reset-p", type=float, default=d.feas_after_reset_p,
                   help="share of feasibility pair endpoints that are a demo's observation after its tool "
                        f"reset, the state the next skill starts from (default {d.feas_after_reset_p}: frames only)")
    p.add_argument("--n-cross-tool-neg", type=int, default=d.n_cross_tool_neg,
                   help="feasibility negatives per tool and step that are another tool's transitions, for tasks "
                        f"whose tools have separate roles (default {d.n_cross_tool_neg}: none)")
    p.add_argument("--n-mined-neg", type=int, default=d.n_mined_neg,
                   help="feasibility negatives per tool and step found by the planner's optimiser against the "
                        f"current head (default {d.n_mined_neg}: none)")
    p.add_argument("--mined-steps", type=int, default=d.mined_steps,
                   help=f"Adam steps per mined batch (default {d.mined_steps})")
    p.add_argument("--neg-latent-prior", choices=("standard", "data"), default=d.neg_latent_prior,
                   help="where random and mined feasibility negatives are drawn: N(0, I) ('standard', the "
                        "reference) or the run's latent prior ('data'), as the planner's --latent-prior "
                        f"searches (default {d.neg_latent_prior})")
    p.add_argument("--reward-relabel-p", type=float, default=d.reward_relabel_p,
                   help="fraction of reward samples whose goal is another demo's, with the Sinkhorn distance "
                        f"recomputed from stored particles (default {d.reward_relabel_p}: own goals only)")
    p.add_argument("--reward-bank-pairs", type=int, default=d.reward_bank_pairs,
                   help=f"relabelled reward pairs computed once per run (default {d.reward_bank_pairs})")
    p.add_argument("--max-trajectories", type=int, default=None, help="use only the first n files")
    p.add_argument("--skill-by-stage", nargs="+", default=None, metavar="STAGE=SKILL", type=_stage_skill,
                   help="use a demo whose configuration starts at STAGE only if it is of SKILL, e.g. "
                        "'uncut=knife cut=gripper one_moved=gripper' (the original's CutRearrange demos: "
                        "the knife iff the dough is uncut); default: every demo")
    p.add_argument("--threads", type=int, default=d.num_threads, help=f"torch CPU threads (default {d.num_threads})")
    p.add_argument("--no-tensorboard", action="store_true", help="do not write TensorBoard events")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _stage_skill(text: str) -> tuple[str, str]:
    """'STAGE=SKILL' -> (stage, skill)."""
    stage, sep, skill = text.partition("=")
    if not (sep and stage and skill):
        raise argparse.ArgumentTypeError(f"expected STAGE=SKILL, got {text!r}")
    return stage, skill


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    """TrainConfig from parsed arguments."""
    d = TrainConfig()

    def ep(specific: int | None, default: int) -> int:
        return specific if specific is not None else (a.epochs if a.epochs is not None else default)

    return TrainConfig(
        stage=a.stage, seed=a.seed, split_seed=a.split_seed, val_fraction=a.val_fraction,
        vae_epochs=ep(a.vae_epochs, d.vae_epochs), skill_epochs=ep(a.skill_epochs, d.skill_epochs),
        bc_epochs=ep(a.bc_epochs, d.bc_epochs), vae_batch_size=a.vae_batch_size,
        vae_beta=a.vae_beta, vae_init=a.vae_init, batch_size=a.batch_size, lr=a.lr,
        n_buffer_neg=a.n_buffer_neg, n_random_neg=a.n_random_neg, head_hidden=a.head_hidden,
        policy_strides=a.policy_strides, policy_ensemble=a.policy_ensemble,
        feasibility_ensemble=a.feasibility_ensemble,
        policy_shift=a.policy_shift, policy_weight_decay=a.policy_weight_decay, goal_recon_p=a.goal_recon_p,
        reward_relabel_p=a.reward_relabel_p, feas_after_reset_p=a.feas_after_reset_p,
        n_cross_tool_neg=a.n_cross_tool_neg, n_mined_neg=a.n_mined_neg, mined_steps=a.mined_steps,
        neg_latent_prior=a.neg_latent_prior, reward_bank_pairs=a.reward_bank_pairs, max_trajectories=a.max_trajectories,
        skill_by_stage=tuple(a.skill_by_stage or ()), num_threads=a.threads,
        tensorboard=not a.no_tensorboard, progress=not a.no_progress)


def main(argv: list[str] | None = None) -> int:
    """CLI entry point; prints the held-out metrics as JSON."""
    a = build_parser().parse_args(argv)
    from diffskill_ros.train.run import train_run  # heavy imports after --help

    metrics = train_run(a.data[0] if len(a.data) == 1 else a.data, a.out, config_from_args(a))
    print(json.dumps(metrics, indent=1, sort_keys=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())

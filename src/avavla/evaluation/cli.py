"""`avavla eval`: success rates of a policy on a Meta-World or LIBERO suite, written to OUT/eval_info.json."""

from __future__ import annotations

import argparse
import json
import shlex
import sys

from avavla.evaluation.policies import BUILTIN_POLICIES


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="avavla eval", description=__doc__)
    p.add_argument("--policy", required=True, help="checkpoint folder, or a baseline: 'expert', 'random'")
    p.add_argument(
        "--suite",
        default="mt10",
        help="mt10, mt50, easy, medium, hard, very_hard, or task names (comma-separated); or LIBERO: libero_spatial, "
        "libero_object, libero_goal, libero_10, libero_90, or tasks like libero_goal:3 (needs avavla[libero])",
    )
    p.add_argument("--episodes-per-task", type=int, default=10)
    p.add_argument("--out", required=True, help="folder for eval_info.json and videos")
    p.add_argument("--seed", type=int, default=0, help="evaluation run seed (episode seeds start at 10_000)")
    p.add_argument("--n-envs", type=int, default=2, help="parallel env worker processes")
    p.add_argument("--max-steps", type=int, help="episode limit; default 500 on Meta-World, the suite's on LIBERO")
    p.add_argument("--n-videos", type=int, default=0, help="episodes to save as mp4 (breadth-first over tasks)")
    p.add_argument("--image-size", type=int, help="default: the checkpoint's, else 64 (LIBERO: 128)")
    p.add_argument(
        "--cameras", help="comma-separated cameras; default: the checkpoint's, else corner2 (LIBERO: image,wrist_image)"
    )
    p.add_argument(
        "--perturb",
        action="append",
        default=[],
        metavar="NAME=SEVERITY[:SEED]",
        help="perturbation to apply, repeatable (lighting, texture, camera_pose, object_mass, "
        "joint_friction, action_noise, observation_delay; embodiment proxies: action_gain, "
        "action_rotation, control_rate)",
    )
    p.add_argument(
        "--fixed-depth", type=int, help="AVA policies: run exactly this many reasoning iterations (no exit gate)"
    )
    p.add_argument("--tau", type=float, help="AVA policies: exit threshold (default: the checkpoint's calibrated tau)")
    p.add_argument(
        "--agreement",
        type=float,
        metavar="ETA",
        help="AVA policies: DeeR-VLA's exit rule in place of the gate: stop once two successive iterations' "
        "executed actions differ by at most ETA (normalised units)",
    )
    p.add_argument("--truncate-tokens", type=int, help="CoT policies: stop reasoning after this many tokens")
    p.add_argument(
        "--truncate-ms",
        type=float,
        help="CoT policies: stop reasoning once a control step has run this many ms (matched latency)",
    )
    p.add_argument(
        "--wording",
        default="canonical",
        choices=("canonical", "heldout"),
        help="instructions: each task's canonical one, or its held-out rewordings (never trained on)",
    )
    p.add_argument("--sync", action="store_true", help="run envs in-process (SyncVectorEnv)")
    p.add_argument("--no-progress", action="store_true")
    return p


def load_policy(name: str, libero: bool = False):
    """A built-in baseline by name, else `AVAPolicy.from_pretrained(name)` on a checkpoint folder (which
    gives a CoTPolicy for the explicit-CoT baseline's folders). `libero`: the suite is LIBERO's (7-d actions)."""
    if libero and name == "expert":
        raise ValueError("--policy expert is Meta-World's scripted experts; LIBERO has none (try --policy random)")
    if name == "random" and libero:
        from avavla.envs.libero.suites import ACTION_DIM

        return BUILTIN_POLICIES[name](action_dim=ACTION_DIM)
    if name in BUILTIN_POLICIES:
        return BUILTIN_POLICIES[name]()
    from avavla.policy import AVAPolicy  # lazy: torch and the model load only for checkpoints

    return AVAPolicy.from_pretrained(name)


def env_overrides(policy, args: argparse.Namespace, libero: bool = False) -> dict:
    """EnvConfig fields: explicit flags, else what the policy was trained on (`policy.config`), else defaults."""
    config = getattr(policy, "config", None)
    size, cams = (128, ("image", "wrist_image")) if libero else (64, ("corner2",))
    out = {"image_size": getattr(config, "image_size", size), "cameras": tuple(getattr(config, "cameras", cams))}
    if args.image_size is not None:
        out["image_size"] = args.image_size
    if args.cameras is not None:
        out["cameras"] = tuple(c for c in args.cameras.split(",") if c)
    return out


def set_budgets(policy, args: argparse.Namespace) -> None:
    """--fixed-depth / --tau / --agreement on an AVA-VLA policy, --truncate-* on a CoT policy; each refused on
    the other."""
    cot = getattr(policy, "name", None) == "cot"
    agreement = getattr(args, "agreement", None)
    if args.fixed_depth is not None or args.tau is not None or agreement is not None:
        if not hasattr(policy, "set_exit") or cot:
            raise SystemExit(f"--fixed-depth/--tau/--agreement need an AVA-VLA checkpoint, not --policy {args.policy}")
        if agreement is not None:
            if args.fixed_depth is not None or args.tau is not None:
                raise SystemExit("--agreement replaces the gate: it takes no --tau and no --fixed-depth")
            if not agreement >= 0:
                raise SystemExit(f"--agreement: ETA must be >= 0 (normalised action units), got {agreement}")
            policy.set_exit_rule("agreement", agreement)
        elif args.fixed_depth is not None:  # tau > 1 never exits early: exactly fixed_depth iterations
            policy.set_exit(tau=2.0, min_steps=args.fixed_depth, max_steps=args.fixed_depth)
        else:
            policy.set_exit(tau=args.tau)
    if args.truncate_tokens is not None or args.truncate_ms is not None:
        if not cot:
            raise SystemExit(f"--truncate-tokens/--truncate-ms need a CoT checkpoint, not --policy {args.policy}")
        try:
            policy.set_truncate(args.truncate_tokens, args.truncate_ms)
        except ValueError as e:
            raise SystemExit(f"avavla eval: {e}") from None


def make_env_config(libero: bool, perturbations: tuple, overrides: dict):
    """The env template: an EnvConfig, or for LIBERO a LiberoEnvConfig (its extra checked here, with the fix)."""
    if not libero:
        from avavla.envs import EnvConfig

        return EnvConfig(perturbations=perturbations, **overrides)
    from avavla.envs.libero.assets import libero_available
    from avavla.envs.libero.env import LiberoEnvConfig, check_perturbations

    reason = libero_available()
    if reason is not None:
        raise ValueError(reason)
    cfg = LiberoEnvConfig(perturbations=perturbations, **overrides)
    check_perturbations(cfg)
    return cfg


def cli_main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    from avavla.envs.libero.suites import is_libero_suite
    from avavla.envs.perturbations import PerturbationSpec
    from avavla.evaluation.evaluate import evaluate

    libero = is_libero_suite(args.suite)
    try:
        policy = load_policy(args.policy, libero)
        set_budgets(policy, args)
        perturbations = tuple(PerturbationSpec.parse(p) for p in args.perturb)
        env_cfg = make_env_config(libero, perturbations, env_overrides(policy, args, libero))
    except (ValueError, OSError) as exc:  # a refused checkpoint or flag is a one-line error, as in `avavla train`
        raise SystemExit(f"avavla eval: {exc}") from None
    info = evaluate(
        policy,
        args.suite,
        args.episodes_per_task,
        seed=args.seed,
        n_envs=args.n_envs,
        max_steps=args.max_steps,
        n_videos=args.n_videos,
        out_dir=args.out,
        env_cfg=env_cfg,
        async_=not args.sync,
        progress=not args.no_progress,
        wording=args.wording,
    )
    summary = {"per_group": info["per_group"], "overall": info["overall"]}
    if hasattr(policy, "usage_summary"):
        summary["reasoning"] = policy.usage_summary()
    print(json.dumps(summary, indent=2))
    print(f"wrote {args.out}/eval_info.json\nreproduce: avavla eval {shlex.join(argv)}", file=sys.stderr)
    return 0

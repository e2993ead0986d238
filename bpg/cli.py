"""``bpg``: the command line. Arguments are parsed here and nowhere else."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _write_json(out: dict, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(out, indent=2))
    print(f"wrote {path}")


def _demo(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.PolicyDemoConfig(
        sample_size=args.sample_size, num_updates=args.updates, runs=args.runs, seed=args.seed
    )
    out = demo.run_policy_demo(config)
    print(demo.format_policy_demo(out))
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    demo.plot_policy_demo(out, str(out_dir / "demo.png"))
    print(f"wrote {out_dir / 'demo.png'}")
    _write_json(out, out_dir / "demo.json")
    return 0


def _quadrature(args: argparse.Namespace) -> int:
    from bpg import demo

    config = demo.DemoConfig(sample_sizes=tuple(args.sizes), seed=args.seed)
    print(demo.format_table(demo.run(config)))
    return 0


def _train(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bpg import training

    algorithm = training.build_algorithm(args.estimator, args.update, args.fisher)
    config = training.RunConfig(
        algorithm=algorithm,
        sample_size=args.sample_size,
        runs=args.runs,
        num_updates=args.updates,
        seed=args.seed,
        learning_rate=tuple(args.learning_rate) if args.learning_rate else None,
    )
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    checkpoint = Path(args.checkpoint) if args.checkpoint else out_dir / "checkpoint.pt"
    bar = tqdm(total=args.updates, desc=algorithm.name, unit="update")

    def progress(j, history):
        bar.n = j + 1
        bar.set_postfix(cost=f"{history.expected_return[-1].mean().item():.4f}")
        bar.refresh()

    history = training.run(
        config,
        checkpoint=checkpoint,
        checkpoint_every=args.checkpoint_every,
        resume=args.resume,
        callback=progress,
    )
    bar.close()
    record = {
        "algorithm": algorithm.name,
        "config": {k: v for k, v in vars(args).items() if k != "handler"},
    } | history.to_dict()
    _write_json(record, out_dir / "history.json")
    _plot_history(history, algorithm.name, out_dir / "learning_curve.png")
    costs = history.expected_return
    print(
        f"expected cost: {costs[0].mean().item():.4f} -> {costs[-1].mean().item():.4f} "
        f"after {history.completed} updates (optimum {training.OPTIMUM})"
        + (" [interrupted]" if history.interrupted else "")
    )
    return 130 if history.interrupted else 0


def _plot_history(history, name: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    from bpg.training import OPTIMUM

    costs = torch.stack(history.expected_return)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(costs.mean(-1), label=name)
    ax.axhline(OPTIMUM, color="black", linestyle=":", label="optimum")
    ax.set_yscale("log")
    ax.set_xlabel("number of updates")
    ax.set_ylabel("expected cost (mean over runs)")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def _reproduce(args: argparse.Namespace) -> int:
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    json_path = Path(args.json) if args.json else out_dir / f"{args.experiment}.json"
    start = time.perf_counter()
    if args.experiment in ("fig3", "fig4", "fig5"):
        from bpg import optimization_experiments as opt

        config = opt.FigureConfig(figure=args.experiment, runs=args.runs, seed=args.seed)
        out = opt.run(
            config,
            progress=lambda name, m: print(
                f"  {name} M={m}: {time.perf_counter() - start:.0f} s", flush=True
            ),
        )
        print(opt.format_summary(out))
        if not args.no_plot:
            opt.plot(out, str(out_dir / f"{args.experiment}.png"))
            print(f"wrote {out_dir / (args.experiment + '.png')}")
    else:
        out = _reproduce_gradient(args, out_dir)
    elapsed = time.perf_counter() - start
    out["elapsed_seconds"] = elapsed
    _write_json(out, json_path)
    print(f"{args.experiment}: {elapsed:.1f} s")
    return 0


def _reproduce_gradient(args: argparse.Namespace, out_dir: Path) -> dict:
    from bpg import gradient_experiments as exp

    if args.experiment == "table2":
        out = exp.table2(exp.Table2Config(runs=args.runs, seed=args.seed))
        print(exp.format_table2(out))
        return out
    if args.experiment == "fig1":
        out = exp.figure1(exp.Figure1Config(runs=args.runs, seed=args.seed))
        print(exp.format_figure1(out))
        if not args.no_plot:
            exp.plot_figure1(out, str(out_dir / "fig1.png"))
            print(f"wrote {out_dir / 'fig1.png'}")
        return out
    config = exp.Figure1Config(
        runs=args.runs, seed=args.seed, reward_noise_variance=args.reward_noise
    )
    out = exp.noisy_rewards(config)
    print("noisy rewards:\n" + exp.format_figure1(out["noisy"]))
    print("noiseless rewards:\n" + exp.format_figure1(out["noiseless"]))
    if not args.no_plot:
        exp.plot_figure1(out["noisy"], str(out_dir / "noisy.png"), reference=out["noiseless"])
        print(f"wrote {out_dir / 'noisy.png'}")
    return out


def _tune(args: argparse.Namespace) -> int:
    from bpg import optimization_experiments as opt
    from bpg import tuning

    start = time.perf_counter()
    config = tuning.TuneConfig(runs_per_point=args.runs_per_point)
    out = tuning.tune(
        config,
        progress=lambda name, m, best: print(
            f"  {name} M={m}: rates {best['rates']}, cost {best['final_cost']:.4f}", flush=True
        ),
    )
    out["evaluation"] = tuning.evaluate(out["best"], runs=args.runs)
    print(opt.format_summary(out["evaluation"]))
    out["elapsed_seconds"] = time.perf_counter() - start
    _write_json(out, Path(args.json))
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="bpg", description="Bayesian quadrature and Bayesian policy gradient."
    )
    commands = parser.add_subparsers(dest="command")

    demo = commands.add_parser(
        "demo", help="the main job: BPG against MCPG on the LQR, same budget"
    )
    demo.add_argument("--sample-size", type=int, default=10, help="paths per update (10)")
    demo.add_argument("--updates", type=int, default=100, help="policy updates (100)")
    demo.add_argument("--runs", type=int, default=500, help="independent runs (500)")
    demo.add_argument("--seed", type=int, default=0, help="random seed (0)")
    demo.add_argument("--out", default="results", help="folder for the plot and JSON (results)")
    demo.set_defaults(handler=_demo)

    quad = commands.add_parser("quadrature", help="BQ against Monte Carlo on a test integral")
    quad.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=[10, 20, 40, 80],
        help="numbers of function evaluations (default: 10 20 40 80)",
    )
    quad.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    quad.set_defaults(handler=_quadrature)

    train = commands.add_parser("train", help="optimise an LQR policy (journal Algorithm 2)")
    train.add_argument("--task", choices=["lqr"], default="lqr", help="the task (lqr)")
    train.add_argument(
        "--estimator",
        choices=["model1", "model2", "mc"],
        default="model1",
        help="gradient estimator (model1)",
    )
    train.add_argument(
        "--update",
        choices=["conventional", "natural", "var", "snr"],
        default="conventional",
        help="update rule (conventional)",
    )
    train.add_argument(
        "--fisher",
        choices=["exact", "mc", "ml"],
        default="exact",
        help="Fisher information: exact, Monte Carlo or model-based (exact)",
    )
    train.add_argument("--sample-size", type=int, default=10, help="paths per update (10)")
    train.add_argument("--updates", type=int, default=100, help="policy updates (100)")
    train.add_argument("--runs", type=int, default=1, help="independent runs, batched (1)")
    train.add_argument("--seed", type=int, default=0, help="random seed (0)")
    train.add_argument(
        "--learning-rate",
        type=float,
        nargs=2,
        default=None,
        metavar=("K1", "K2"),
        help="initial learning rates (default: the journal's Table 3)",
    )
    train.add_argument("--out", default="results/train", help="output folder (results/train)")
    train.add_argument("--checkpoint", default=None, help="checkpoint file (OUT/checkpoint.pt)")
    train.add_argument("--checkpoint-every", type=int, default=10, help="updates (10)")
    train.add_argument("--resume", action="store_true", help="continue from the checkpoint")
    train.set_defaults(handler=_train)

    tune = commands.add_parser(
        "tune", help="best initial learning rates of each algorithm on one common grid"
    )
    tune.add_argument(
        "--runs-per-point", type=int, default=160, help="runs per grid point (160; 49 points)"
    )
    tune.add_argument(
        "--runs",
        type=int,
        default=10_000,
        help="runs of the evaluation at the chosen rates (10000)",
    )
    tune.add_argument("--json", default="results/tune.json", help="output (results/tune.json)")
    tune.set_defaults(handler=_tune)

    rep = commands.add_parser("reproduce", help="reproduce a table or figure of the journal paper")
    rep.add_argument(
        "experiment",
        choices=["table2", "fig1", "noisy", "fig3", "fig4", "fig5"],
        help="table2: bandit; fig1: LQR gradient errors; noisy: fig1 with noisy "
        "rewards (journal Figure 2); fig3-5: policy optimisation",
    )
    rep.add_argument("--runs", type=int, default=10_000, help="independent runs (default 10000)")
    rep.add_argument("--seed", type=int, default=0, help="random seed (default: 0)")
    rep.add_argument(
        "--reward-noise",
        type=float,
        default=1.0,
        help="reward noise variance for `noisy` (default: 1)",
    )
    rep.add_argument("--out", default="results", help="folder for figures and JSON (results/)")
    rep.add_argument("--json", default=None, help="path of the JSON of numbers")
    rep.add_argument("--no-plot", action="store_true", help="skip the figure")
    rep.set_defaults(handler=_reproduce)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:  # the main job on built-in defaults
        args = parser.parse_args(["demo"])
    for name in ("runs", "updates", "sample_size", "checkpoint_every"):
        if getattr(args, name, 1) < 1:
            parser.error(
                f"--{name.replace('_', '-')} must be at least 1, got {getattr(args, name)}"
            )
    return args.handler(args)


if __name__ == "__main__":
    sys.exit(main())

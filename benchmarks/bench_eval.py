"""Evaluation throughput (env steps/s): 1 and 2 workers, local processes and Ray.

Every configuration runs the same chained open-loop episodes on the same test
cases through ``trainer.evaluation.paper_tables.run_jobs``, in this one process; runners
are started once (start-up reported apart), then rounds are interleaved so
drift of a shared machine hits all alike, after one untimed warm-up round
(every worker's envs built). Reported: the median env steps/s
over rounds and its ratio to one local worker. The records of every
configuration are also checked to be identical (they must be, see
``trainer/evaluation/runners.py``).

Models: ``--models DIR`` if given, else untrained checkpoints of the
baselines' size (3x256), which cost the same per step as trained ones. Ray
rows appear when Ray is installed (``pip install '.[ray]'``). Run it on an idle
machine: the two-worker rows need both cores.

    python benchmarks/bench_eval.py [--quick] [--limit 2] [--steps-per-stage 100] [--rounds 3]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
import warnings
from pathlib import Path

warnings.filterwarnings("ignore")
from trainer.evaluation.paper_tables import build_jobs, run_jobs  # noqa: E402
from trainer.evaluation.runners import available_models, make_runner  # noqa: E402
from trainer.evaluation.testset import load_testset  # noqa: E402
from trainer.evaluation.variants import OPEN  # noqa: E402
from trainer.policy import save_untrained  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", default=None, help="model directory (default: untrained 3x256)")
    ap.add_argument("--limit", type=int, default=2, help="cases per test-set cell")
    ap.add_argument("--steps-per-stage", type=int, default=100)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--chunk", type=int, default=16, help="episodes per runner call")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--quick", action="store_true",
                    help="a smoke run: 1 case per cell, 10 steps per stage, 1 round")
    args = ap.parse_args()
    if args.quick:
        args.limit, args.steps_per_stage, args.rounds = 1, 10, 1

    with tempfile.TemporaryDirectory() as tmp:
        models_dir = Path(args.models) if args.models else Path(tmp)
        if args.models is None:
            for i, task in enumerate(("rotate-x", "rotate-y", "rotate-z")):
                save_untrained(models_dir / task, task, hidden=256, layers=3, seed=i)
        cases = load_testset(limit=args.limit)
        jobs, notes = build_jobs(cases, [OPEN], available_models(models_dir),
                                 args.steps_per_stage)
        for note in notes:
            print("note:", note)
        configs = [("local", 1), ("local", 2)]
        if not args.no_ray:
            try:
                import ray
            except ImportError:
                print("ray not installed: Ray rows skipped")
            else:
                from trainer.backends import init_ray

                # one instance for both Ray rows: 1 + 2 actors of one (logical) CPU each
                init_ray(num_cpus=3)
                configs += [("ray", 1), ("ray", 2)]
        try:
            run(configs, models_dir, jobs, args)
        finally:
            if ("ray", 1) in configs:
                ray.shutdown()


def run(configs, models_dir: Path, jobs, args) -> None:
    from contextlib import ExitStack

    rates: dict[tuple[str, int], list[float]] = {c: [] for c in configs}
    startup: dict[tuple[str, int], float] = {}
    reference = None
    with ExitStack() as stack:
        runners = {}
        for backend, workers in configs:
            t0 = time.perf_counter()
            runner, parallel = stack.enter_context(make_runner(backend, models_dir, workers))
            run_jobs(jobs[:1], runner, parallel, progress=False)  # models loaded
            startup[backend, workers] = time.perf_counter() - t0
            runners[backend, workers] = (runner, parallel)
        for round_ in range(args.rounds + 1):  # round 0 warms up (every worker's envs made)
            for config, (runner, parallel) in runners.items():
                t0 = time.perf_counter()
                rows = run_jobs(jobs, runner, parallel, args.chunk, progress=False)
                elapsed = time.perf_counter() - t0
                if round_:
                    rates[config].append(sum(r.steps for r in rows) / elapsed)
                if reference is None:
                    reference = rows
                elif rows != reference:
                    raise SystemExit(f"{config}: records differ from the first configuration")
    steps = sum(r.steps for r in reference or [])
    print(f"{len(jobs)} episodes, {steps} env steps per round, {args.rounds} round(s), "
          f"chunk {args.chunk}")
    base = statistics.median(rates["local", 1])
    print(f"{'backend':8} {'workers':>7} {'start s':>8} {'steps/s':>9} {'vs local-1':>10}")
    for (backend, workers), values in rates.items():
        med = statistics.median(values)
        print(f"{backend:8} {workers:7d} {startup[backend, workers]:8.1f} {med:9.0f} "
              f"{med / base:10.2f}")
    print("records identical across all configurations: yes")


if __name__ == "__main__":
    main()

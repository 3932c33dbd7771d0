"""What HTTP costs: the same episode in-process (``Executor.run``) and via ``/episode``.

One process runs both sides, interleaved: an in-process executor on the
shipped models, and a ``python -m service`` server on 127.0.0.1 (one pool
thread, so both sides use one core) driven by ``service.client``. Reports the
median wall time per episode of each and their ratio; the HTTP side includes
validation, the JSON trajectory and the loopback round trip. A second table
does the same for ``/act`` (one observation) against ``Policy.act``.

    python benchmarks/bench_service.py [--models models] [--rounds 7]
"""

from __future__ import annotations

import argparse
import statistics
import time
import warnings
from pathlib import Path

import numpy as np
import torch

warnings.filterwarnings("ignore")
from service.client import Client  # noqa: E402
from service.registry import load_models  # noqa: E402
from service.testing import serve  # noqa: E402
from trainer.executor import EpisodeRequest, Executor  # noqa: E402

YAW = [float(np.cos(0.6)), 0.0, 0.0, float(np.sin(0.6))]


def timed(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="models")
    ap.add_argument("--rounds", type=int, default=7)
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the server's TORCH_THREADS=1: tiny GEMMs, threads only spin
    models = load_models(Path(args.models)).models
    executor = Executor(models)
    request = EpisodeRequest(rotation=YAW, sequence="zxz", seed=3, record="trajectory")
    name = sorted(models)[0]
    policy = models[name]
    obs, goal = np.zeros(61), np.zeros(7)
    goal[3] = 1.0
    with serve({"MODELS_DIR": args.models, "POOL_THREADS": "1"}) as server, \
            Client(server.url, timeout=120) as client:
        body = {"rotation": {"quaternion": YAW}, "sequence": "zxz", "seed": 3}
        client.post_episode(body)  # warm both sides
        executor.run(request)
        local_ep = timed(lambda: executor.run(request), args.rounds)
        http_ep = timed(lambda: client.post_episode(body), args.rounds)
        local_act = timed(lambda: policy.act(obs, goal), args.rounds * 20)
        http_act = timed(lambda: client.act(name, obs.tolist(), goal.tolist()), args.rounds * 20)
    print(f"/episode (1 stage, 100 steps, trajectory): in-process {local_ep * 1e3:.0f} ms, "
          f"HTTP {http_ep * 1e3:.0f} ms, ratio HTTP/in-process {http_ep / local_ep:.2f}")
    print(f"/act (one row): in-process {local_act * 1e3:.2f} ms, HTTP {http_act * 1e3:.2f} ms, "
          f"ratio {http_act / local_act:.1f}")


if __name__ == "__main__":
    main()

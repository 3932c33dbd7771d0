"""What HTTP costs: the same episode in-process (``Executor.run``) and via ``/episode``.

One process runs both sides, interleaved: an in-process executor on the
shipped models, and a ``python -m service`` server on 127.0.0.1 (one pool
thread, so both sides use one core) driven by ``service.client``. Reports the
median wall time per episode of each and their ratio; the HTTP side includes
validation, the JSON trajectory and the loopback round trip. A second table
does the same for ``/act`` (one observation) against ``Policy.act``.

Then, on the same server, what issue 9's hardening is for: ``/healthz`` p99
while a 1.9 MB junk ``/act`` body (470,000 strings) is being refused, and
``/act`` p50 while a video renders on the only pool thread (``/act`` has its own
pool); each as the median over rounds, beside the same probe on an idle server.

    python benchmarks/bench_service.py [--models models] [--rounds 7] [--video-size 480]
"""

from __future__ import annotations

import argparse
import json
import statistics
import threading
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import httpx
import numpy as np
import torch

warnings.filterwarnings("ignore")
from service.client import Client  # noqa: E402
from service.registry import load_models  # noqa: E402
from service.testing import serve  # noqa: E402
from trainer.chain.executor import Executor  # noqa: E402
from trainer.chain.request import EpisodeRequest  # noqa: E402

YAW = [float(np.cos(0.6)), 0.0, 0.0, float(np.sin(0.6))]


def timed(fn, rounds: int) -> float:
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def quantile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))]


def probe_while(url: str, busy: Callable[[], None], probe: Callable[[httpx.Client], None],
                pause_s: float = 0.01) -> tuple[list[float], float]:
    """Latencies of ``probe`` (own thread, own connection) while ``busy()`` runs; busy's time."""
    latencies: list[float] = []
    stop = threading.Event()

    def run() -> None:
        with httpx.Client(base_url=url, timeout=60, trust_env=False) as c:
            probe(c)  # connection set up outside the measurement
            while not stop.is_set():
                t0 = time.perf_counter()
                probe(c)
                latencies.append(time.perf_counter() - t0)
                time.sleep(pause_s)

    thread = threading.Thread(target=run)
    thread.start()
    time.sleep(0.2)
    t0 = time.perf_counter()
    busy()
    took = time.perf_counter() - t0
    stop.set()
    thread.join()
    return latencies, took


def hardening(url: str, name: str, rounds: int, video_size: int) -> None:
    """/healthz p99 during junk /act refusals; /act p50 during a video on the only thread."""
    junk = json.dumps({"model": name, "observation": ["a"] * 470_000,
                       "desired_goal": [0.0] * 7}, separators=(",", ":")).encode()
    act = {"model": name, "observation": [0.0] * 61, "desired_goal": [0, 0, 0, 1, 0, 0, 0]}
    video = {"rotation": {"quaternion": YAW}, "sequence": "zxz", "seed": 3,
             "steps_per_stage": 100}

    def healthz(c: httpx.Client) -> None:
        assert c.get("/healthz").status_code == 200

    def act_call(c: httpx.Client) -> None:
        assert c.post("/act", json=act).status_code == 200

    with httpx.Client(base_url=url, timeout=600, trust_env=False) as c:
        def refuse_junk() -> None:
            for _ in range(3):
                r = c.post("/act", content=junk, headers={"content-type": "application/json"})
                assert r.status_code == 422, r.text[:200]

        def render() -> None:
            r = c.post("/episode/video", params={"size": video_size, "max_frames": 150},
                       json=video)
            assert r.status_code == 200, r.text[:200]

        idle_h, junk_h, junk_t, idle_a, video_a, video_t = [], [], [], [], [], []
        for _ in range(rounds):
            lat, _ = probe_while(url, lambda: time.sleep(1.0), healthz)
            idle_h.append(quantile(lat, 0.99))
            lat, took = probe_while(url, refuse_junk, healthz)
            junk_h.append(quantile(lat, 0.99))
            junk_t.append(took / 3)
        for _ in range(max(1, rounds // 2)):
            lat, _ = probe_while(url, lambda: time.sleep(1.0), act_call, pause_s=0.02)
            idle_a.append(statistics.median(lat))
            lat, took = probe_while(url, render, act_call, pause_s=0.02)
            video_a.append(statistics.median(lat))
            video_t.append(took)
    ms = 1e3
    print(f"/healthz p99 while a 1.9 MB junk /act is refused: {statistics.median(junk_h) * ms:.1f}"
          f" ms (idle {statistics.median(idle_h) * ms:.1f} ms); each refusal "
          f"{statistics.median(junk_t) * ms:.0f} ms (422); {rounds} rounds")
    print(f"/act p50 while a {video_size} px 150-frame video renders: "
          f"{statistics.median(video_a) * ms:.2f} ms (idle {statistics.median(idle_a) * ms:.2f}"
          f" ms); the video took {statistics.median(video_t):.1f} s; {len(video_a)} rounds")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--models", default="models")
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--video-size", type=int, default=480)
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the server's TORCH_THREADS=1: tiny GEMMs, threads only spin
    models = load_models(Path(args.models)).models
    executor = Executor(models)
    request = EpisodeRequest(rotation=YAW, sequence="zxz", seed=3, record="trajectory")
    name = sorted(models)[0]
    policy = models[name]
    obs, goal = np.zeros(61), np.zeros(7)
    goal[3] = 1.0
    with serve({"MODELS_DIR": args.models, "POOL_THREADS": "1", "QUEUE_SIZE": "0",
                "VIDEO_MAX_SIZE": str(max(480, args.video_size))}) as server, \
            Client(server.url, timeout=120) as client:
        body = {"rotation": {"quaternion": YAW}, "sequence": "zxz", "seed": 3}
        client.post_episode(body)  # warm both sides
        executor.run(request)
        local_ep = timed(lambda: executor.run(request), args.rounds)
        http_ep = timed(lambda: client.post_episode(body), args.rounds)
        local_act = timed(lambda: policy.act(obs, goal), args.rounds * 20)
        http_act = timed(lambda: client.act(name, obs.tolist(), goal.tolist()), args.rounds * 20)
        hardening(server.url, name, args.rounds, args.video_size)
    print(f"/episode (1 stage, 100 steps, trajectory): in-process {local_ep * 1e3:.0f} ms, "
          f"HTTP {http_ep * 1e3:.0f} ms, ratio HTTP/in-process {http_ep / local_ep:.2f}")
    print(f"/act (one row): in-process {local_act * 1e3:.2f} ms, HTTP {http_act * 1e3:.2f} ms, "
          f"ratio {http_act / local_act:.1f}")


if __name__ == "__main__":
    main()

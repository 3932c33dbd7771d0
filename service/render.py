"""Episode videos: a kinematic replay of a recorded episode, rendered headless into a GIF.

The episode is run once (record='full') and every frame is drawn by setting a
render env's joints and cube to the recorded observation, so the video shows
exactly the response's trajectory without simulating it twice. The goal marker
is the env's own target body, moved by ``_render_callback`` to the current
stage's goal (offset 0.15 m in x, as upstream draws it).

Rendering needs an OpenGL context; the service sets ``MUJOCO_GL=egl`` (Mesa
renders on the CPU, no display). An EGL context is bound to the thread that
made it current, so each pool thread keeps its own render envs.
"""

from __future__ import annotations

import io
import logging
import threading
from collections import OrderedDict
from typing import Any

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from service.pool import check_deadline
from trainer.hand.constants import CHAIN_ENV_TASK
from trainer.hand.env import HandRotateEnv, make_env

log = logging.getLogger("service.render")

STEP_SECONDS = 0.04
"""Simulated time of one env step (20 substeps of 2 ms): a real-time video plays at 25 fps."""
ENVS_PER_THREAD = 2
"""Render envs kept per thread (one per frame size); more sizes evict the oldest."""
CAPTION_HEIGHT = 0.12
"""Caption strip height as a fraction of the frame side."""

_unavailable: str | None = None
_unavailable_lock = threading.Lock()


class RenderUnavailable(RuntimeError):
    """No OpenGL context could be made (no EGL libraries, or no GPU/Mesa driver)."""


def _mark_unavailable(reason: str) -> None:
    global _unavailable
    with _unavailable_lock:
        _unavailable = reason


class Renderer:
    """Per-thread render envs by frame size; ``gif(record, ...)`` draws one episode."""

    def __init__(self) -> None:
        self._local = threading.local()

    def _env(self, size: int) -> HandRotateEnv:
        if _unavailable is not None:
            raise RenderUnavailable(_unavailable)
        cache: OrderedDict[int, HandRotateEnv] | None = getattr(self._local, "envs", None)
        if cache is None:
            cache = self._local.envs = OrderedDict()
        env = cache.get(size)
        if env is None:
            try:
                env = make_env(CHAIN_ENV_TASK, render_mode="rgb_array", width=size, height=size)
                env.reset(seed=0)
                env.render()  # creates the GL context now, so failure is reported here
            except Exception as exc:
                reason = (f"rendering is unavailable on this server ({type(exc).__name__}: "
                          f"{exc}); it needs MUJOCO_GL=egl and the EGL/Mesa libraries "
                          "(libegl1 libegl-mesa0 libgl1-mesa-dri libgbm1)")
                log.error("%s", reason)
                _mark_unavailable(reason)
                raise RenderUnavailable(reason) from exc
            cache[size] = env
            while len(cache) > ENVS_PER_THREAD:
                _, old = cache.popitem(last=False)
                old.close()
        cache.move_to_end(size)
        return env

    def gif(self, record: dict[str, Any], size: int, max_frames: int) -> bytes:
        """A looping GIF of the recorded episode, at most ``max_frames`` frames of size x size."""
        env = self._env(size)
        env.bind_render_context()
        obs = np.asarray(record["trajectory"]["observation"], dtype=np.float64)
        frames_at = _frame_indices(len(obs), max_frames)
        stride = (len(obs) - 1) / max(len(frames_at) - 1, 1)
        stage_of = _stage_index(record["stages"], len(obs))
        captions = [_caption_text(record, stage_of[t], t) for t in frames_at]
        font = _fit_font(max(captions, key=len), size)
        images: list[Image.Image] = []
        for t in frames_at:
            check_deadline()  # ~20 ms a frame: a long video stops at its deadline too
            k = stage_of[t]
            stage = record["stages"][k] if record["stages"] else None
            goal = np.asarray(stage["goal"] if stage else record["target"], dtype=np.float64)
            env.show_observation(obs[t], goal)
            frame = env.render()
            images.append(_caption(frame, captions[len(images)], font))
        buf = io.BytesIO()
        duration = max(20, round(1000 * STEP_SECONDS * stride))
        images[0].save(buf, format="GIF", save_all=True, append_images=images[1:],
                       duration=duration, loop=0)
        return buf.getvalue()


def _frame_indices(n: int, max_frames: int) -> list[int]:
    """At most ``max_frames`` evenly spaced states, always the first and the last."""
    if n <= max_frames:
        return list(range(n))
    return [round(i * (n - 1) / (max_frames - 1)) for i in range(max_frames)]


def _stage_index(stages: list[dict[str, Any]], n: int) -> list[int]:
    """Which stage each trajectory state belongs to (state 0 to the first stage)."""
    out = [0] * n
    t = 1
    for k, stage in enumerate(stages):
        for _ in range(int(stage["steps"])):
            if t < n:
                out[t] = k
            t += 1
    for i in range(t, n):
        out[i] = max(len(stages) - 1, 0)
    return out


def _caption_text(record: dict[str, Any], k: int, t: int) -> str:
    stages = record["stages"]
    if not stages:
        return f"no rotation needed   step {t}"
    stage = stages[k]
    axis = stage["axis"] if stage["axis"] is not None else "end-to-end"
    return (f"stage {k + 1}/{len(stages)}: {axis} {stage['angle']:+.2f} rad "
            f"({stage['model']})  t={t}/{record['steps']}")


def _fit_font(text: str, side: int) -> Any:
    """The largest default font (up to side/16 px) in which ``text`` fits the frame's width."""
    px = max(8, side // 16)
    while True:
        try:
            font = ImageFont.load_default(size=px)
        except (TypeError, OSError):  # Pillow without FreeType: the fixed bitmap font
            return ImageFont.load_default()
        if px <= 8 or font.getlength(text) <= side - 8:
            return font
        px -= 1


def _caption(frame: np.ndarray, text: str, font: Any) -> Image.Image:
    img = Image.fromarray(np.ascontiguousarray(frame))
    side = img.height
    strip = max(12, int(side * CAPTION_HEIGHT))
    draw = ImageDraw.Draw(img)
    draw.rectangle([0, side - strip, img.width, side], fill=(0, 0, 0))
    draw.text((4, side - strip + 2), text, fill=(255, 255, 255), font=font)
    return img


__all__ = ["RenderUnavailable", "Renderer"]

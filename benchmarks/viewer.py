"""Benchmark of `kippo view` start-up (not a test): the real command in a fresh process, as a
user runs it, to the first frame rendered in a headless Chromium, split into its stages, written
into its own section of docs/benchmarks.md.

    uv run python -m benchmarks viewer [CHECKPOINT] [--episodes 3] [--repeats 3]

Stages: the command prints its own ("ready in ... (imports, load, rollout, scene, first
frame)": viz.cli), `interpreter and CLI` is the time from the process' start to that point
(Python, tyro, the `kippo` dispatcher), and `browser` is from the URL being printed to a
non-blank 3D canvas in the page (page load, viser's client, the scene's meshes, the first WebGL
draw by SwiftShader). Without a checkpoint a short InvertedPendulum-v4 KIPPO run is trained
first (not timed). Each repeat is a new process; the table has the median. As benchmarks.inspect_stages,
two conditions: without a bytecode cache (PYTHONDONTWRITEBYTECODE=1: every import compiled from
source) and with Python's usual cache, warmed by one run first.
"""

from __future__ import annotations

import io
import os
import platform
import re
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from typing import Optional

import numpy as np
from PIL import Image

import koopman_tools
from dataclasses import dataclass

import tyro

from benchmarks.report import command, parse, write_section
from kippo.config import TrainConfig
from kippo.training import train

CHROMIUM = os.environ.get("KIPPO_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
                 "--disable-dev-shm-usage", "--disable-gpu-sandbox"]
VIEWPORT = {"width": 1200, "height": 760}
MIN_VARIANCE = 20.0  # per-pixel variance of the 3D-canvas region; a blank canvas is ~0
STAGE_LINE = re.compile(r"ready in ([\d.]+) s \((.*)\)")


def canvas_variance(png: bytes) -> float:
    """Pixel variance of the part of the page only the 3D canvas covers (left of the control
    panel, below the software-rendering notice): ~0 until the scene is drawn."""
    img = np.asarray(Image.open(io.BytesIO(png)).convert("L"), dtype=np.float64)
    h, w = img.shape
    return float(img[int(0.22 * h):, : int(0.68 * w)].var())


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _checkpoint(tmp: str) -> str:
    cfg = TrainConfig(env_id="InvertedPendulum-v4", algo="kippo", total_timesteps=4 * 2048,
                      run_dir=os.path.join(tmp, "ip"), progress=False, track_tensorboard=False)
    return train(cfg)[0].checkpoint


def time_view(checkpoint: str, episodes: int, env: dict, browser=None, timeout: float = 120.0) -> dict:
    """One `python -m kippo.cli view CHECKPOINT` from process start: its stages (seconds), the
    URL's time and, with a playwright browser, the first rendered frame's."""
    cmd = [sys.executable, "-m", "kippo.cli", "view", checkpoint, "--port", str(_free_port()),
           "--episodes", str(episodes)]
    t0 = time.perf_counter()
    # SIGINT back to its default in the child: a bench started in the background (`... &`) has it
    # ignored, and an ignored SIGINT would never reach `kippo view`'s Ctrl+C handling
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**env, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    out: list[str] = []
    try:
        stages: Optional[dict] = None
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(f"{' '.join(cmd)} exited before printing a URL:\n" + "".join(out)[-3000:])
            out.append(line)
            m = STAGE_LINE.search(line)
            if m:
                stages = {k: float(v) for k, v in (p.rsplit(" ", 1) for p in m.group(2).split(", "))}
            m = re.search(r"open (http://\S+)", line)
            url = m.group(1) if m else None
        t_url = time.perf_counter() - t0
        assert stages is not None, "".join(out)
        res = {"interpreter and CLI": t_url - sum(stages.values()), **stages, "url": t_url}
        if browser is not None:
            page = browser.new_page(viewport=VIEWPORT)
            t_page = time.perf_counter()
            page.goto(url)
            while time.perf_counter() - t_page < timeout:
                if canvas_variance(page.screenshot()) > MIN_VARIANCE:
                    break
                time.sleep(0.05)
            else:
                raise RuntimeError(f"the canvas stayed blank for {timeout:.0f} s")
            t_frame = time.perf_counter() - t0
            res["browser"] = t_frame - t_url
            res["first frame in the browser"] = t_frame
            page.close()
        return res
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def _browser():
    """(playwright, browser) or (None, None) without Chromium or playwright."""
    if not os.path.exists(CHROMIUM):
        print(f"viz.bench: no Chromium at {CHROMIUM}: server-side stages only", file=sys.stderr)
        return None, None
    try:
        from playwright.sync_api import sync_playwright  # optional (dev group): without it, server-side stages only
    except ImportError:
        print("viz.bench: playwright missing: server-side stages only", file=sys.stderr)
        return None, None
    pw = sync_playwright().start()
    return pw, pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)


ROWS = ("interpreter and CLI", "imports", "load", "rollout", "scene", "first frame", "browser")


@dataclass
class ViewerBenchConfig:
    """Time `kippo view` from process start to the first frame rendered in a headless Chromium."""

    checkpoint: tyro.conf.Positional[Optional[str]] = None
    """the checkpoint to view (default: a short InvertedPendulum-v4 KIPPO run, trained first)"""
    episodes: int = 3
    repeats: int = 3
    """fresh processes per condition (the table has the median)"""
    out: str = "docs/benchmarks.md"
    """where to write the report ('' to skip)"""


def main(argv: list[str]) -> int:
    args = parse(ViewerBenchConfig, argv, "viewer")
    base = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    pw, browser = _browser()
    try:
        with tempfile.TemporaryDirectory() as tmp:
            ckpt = args.checkpoint or _checkpoint(tmp)
            cached = {k: v for k, v in base.items() if k != "PYTHONDONTWRITEBYTECODE"}
            cached["PYTHONPYCACHEPREFIX"] = os.path.join(tmp, "pycache")
            columns = []
            for cond, env in (("no bytecode cache", {**base, "PYTHONDONTWRITEBYTECODE": "1"}),
                              ("bytecode cache", cached)):
                if cond == "bytecode cache":
                    time_view(ckpt, args.episodes, env)  # warm-up: fills the cache (not timed)
                runs = [time_view(ckpt, args.episodes, env, browser) for _ in range(args.repeats)]
                columns.append((cond, {k: statistics.median(r[k] for r in runs) for k in runs[0]}))
                print(cond, runs, flush=True)
        m = koopman_tools.load(ckpt)
        first = "first frame in the browser" if browser is not None else "url"
        parts = ["## kippo view start-up", "",
                 f"Written by `{command('viewer', args)}` on "
                 f"{time.strftime('%Y-%m-%d %H:%M')}: `kippo view CHECKPOINT --episodes {args.episodes}` as a fresh "
                 f"process, median of {args.repeats}, on {m.env_id} at step {m.ckpt['global_step']}; "
                 f"{os.cpu_count()} cores, Python {platform.python_version()}"
                 + (", headless Chromium (SwiftShader WebGL)." if browser is not None else ", no browser.")
                 + " Stages in the order they run; `first frame` is the server drawing frame 0, `browser` the page "
                 "from the printed URL to a non-blank 3D canvas.", "",
                 "| stage (s) | " + " | ".join(c for c, _ in columns) + " |", "|---|" + "---:|" * len(columns)]
        for k in ROWS:
            if all(k in r for _, r in columns):
                parts.append(f"| {k} | " + " | ".join(f"{r[k]:.2f}" for _, r in columns) + " |")
        parts.append(f"| **{'to the first rendered frame' if browser is not None else 'to the URL'}** | "
                     + " | ".join(f"**{r[first]:.1f}**" for _, r in columns) + " |")
        section = "\n".join(parts) + "\n"
        if args.out:
            write_section(args.out, "benchmarks.viewer", section)
        print(section)
    finally:
        if browser is not None:
            browser.close()
            pw.stop()
    return 0


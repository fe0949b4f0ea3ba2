"""Shared helpers for bench scripts: timing, machine description, JSON output."""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from collections.abc import Callable
from pathlib import Path


def cpu_model() -> dict:
    """The CPU's model name and the vector / matrix extensions that change which backend and
    precision win (the VM's host CPU differs between sessions: Intel with AMX and AVX-512 on
    one day, AMD with AVX2 only on another)."""
    name, flags = "", set()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            if key.strip() == "model name" and not name:
                name = value.strip()
            elif key.strip() == "flags" and not flags:
                flags = set(value.split())
    except OSError:
        pass
    isa = [f for f in ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16",
                       "amx_tile") if f in flags]
    return {"model": name or platform.processor() or platform.machine(), "isa": isa}


def machine() -> dict:
    import torch
    return {
        "cpu": platform.processor() or platform.machine(),
        "cpu_model": cpu_model(),
        "cores": os.cpu_count(),
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python": platform.python_version(),
        "load_avg_1m": os.getloadavg()[0],
    }


def time_call(fn: Callable[[], object], warmup: int = 3, min_runs: int = 10,
              min_seconds: float = 1.0) -> dict:
    """Per-call wall time in ms: median, p10, p90 over at least `min_runs` calls."""
    for _ in range(warmup):
        fn()
    times = []
    start = time.perf_counter()
    while len(times) < min_runs or time.perf_counter() - start < min_seconds:
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1e3)
    times.sort()
    q = lambda p: times[min(len(times) - 1, int(p * len(times)))]  # noqa: E731
    return {"median_ms": statistics.median(times), "p10_ms": q(0.1), "p90_ms": q(0.9),
            "runs": len(times)}


def write_json(path: str | Path, payload: dict) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(payload, indent=2))
    os.replace(tmp, path)
    print(f"wrote {path}")


def new_figure(size: tuple[float, float] = (6, 4)):
    """(fig, ax) on the headless Agg backend."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt.subplots(figsize=size)


def success_errorbar(ax, x: list[float], points: list[dict], **kw) -> None:
    """Success in % with its 95 % Wilson interval, from result dicts (success_rate, ci95)."""
    y = [100 * p["success_rate"] for p in points]
    err = [[100 * max(0.0, p["success_rate"] - p["ci95"][0]) for p in points],
           [100 * max(0.0, p["ci95"][1] - p["success_rate"]) for p in points]]
    ax.errorbar(x, y, yerr=err, marker="o", capsize=3, **kw)


def save_success_plot(fig, ax, path: Path, xlabel: str, title: str,
                      legend_loc: str | None = None) -> None:
    """The common finish of a success (%) plot, written atomically and closed."""
    import matplotlib.pyplot as plt
    ax.set_xlabel(xlabel)
    ax.set_ylabel("success (%)")
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend_loc)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    plt.close(fig)


def _building(r) -> bool:
    try:
        return r.json().get("engines") == "building"
    except ValueError:
        return False


def wait_http(url: str, proc, what: str, timeout_s: float = 300.0) -> None:
    """Until GET `url` answers 200; raises ConfigError when `proc` (a Popen) exits first or
    the time runs out."""
    import httpx

    from ragdp.errors import ConfigError
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            r = httpx.get(url, timeout=1)
            # a server's /readyz says "engines": "building" while it serves on the eager
            # network after a fast start: wait for the engines it will be measured on
            if r.status_code == 200 and not (url.endswith("/readyz") and _building(r)):
                return
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise ConfigError(f"{what} exited with {proc.returncode}")
        time.sleep(0.5)
    raise ConfigError(f"{what} did not answer {url} within {timeout_s:.0f} s")


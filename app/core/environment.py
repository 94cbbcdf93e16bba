"""What a result was made with: Python, CPU and the versions of the libraries that shape it.

Recorded in `synth.json`, the benchmark report and the bench JSONs, because the same seeds gave
different simulated datasets in two set-ups (docs/notes/sim.md, "Reproducibility"): with the
versions written beside a result, a figure that does not come back can be traced to a library.
"""

from __future__ import annotations

import platform
from functools import lru_cache
from importlib import metadata

PACKAGES = ("numpy", "scipy", "torch", "open3d", "opencv-contrib-python-headless", "trimesh", "pybullet",
            "pillow", "viser", "rerun-sdk")
"""The distributions whose versions are recorded (the simulator, geometry and the scorer use them)."""


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


@lru_cache(maxsize=1)
def environment() -> dict:
    """{"python", "machine", "cpu", "packages": {name: version or None}} of this process."""
    versions = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return {"python": platform.python_version(), "machine": platform.machine(), "cpu": _cpu_model(),
            "packages": versions}


def describe(env: dict | None = None) -> str:
    """One line for a report: 'Python 3.11.7, numpy 2.4.6, ... on <cpu>'."""
    env = env or environment()
    pk = ", ".join(f"{k} {v}" for k, v in env["packages"].items() if v)
    return f"Python {env['python']}, {pk}; {env['cpu']} ({env['machine']})"

"""What a measured figure depends on: the versions of the packages that compute it and the CPU
that ran it (a leaf, like errors.py).

The simulator's numbers are deterministic for one set of versions on one instruction set;
another MuJoCo release, another NumPy or OpenCV, or a CPU whose SIMD paths round differently
can move them (the die and the ball are chaotic in places). So every pinned or reported
figure carries :func:`environment` beside it: ``bench`` results, ``reproduce`` reports, the
speed benchmarks, and the tests' pins (tests/golden/pins.json).
"""

from __future__ import annotations

import os
import platform
from importlib import metadata
from pathlib import Path

# The packages whose versions decide the numbers (physics, images, models, the studio).
PACKAGES = ("mujoco", "numpy", "opencv-python-headless", "torch", "viser", "trimesh", "pyserial")

# CPU flags that choose a SIMD code path in NumPy, OpenCV, MuJoCo or torch (x86 and Arm names).
SIMD_PREFIXES = ("sse", "ssse", "avx", "fma", "f16c", "amx", "asimd", "sve", "neon", "fphp")


def versions() -> dict[str, str]:
    """Python, tactile-studio and :data:`PACKAGES`: name -> version ("not installed" if absent)."""
    from tactile_studio import __version__

    out = {"python": platform.python_version(), "tactile-studio": __version__}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def cpu(cpuinfo: Path = Path("/proc/cpuinfo")) -> dict:
    """The machine (``uname -m``), the CPU's model name, core count and its SIMD flags (sorted)."""
    model, flags = platform.processor() or "unknown", set()
    try:
        text = cpuinfo.read_text(errors="replace")
    except OSError:
        text = ""
    for line in text.splitlines():
        key, _, value = line.partition(":")
        key = key.strip().lower()
        if key == "model name" and model in ("", "unknown", platform.machine()):
            model = value.strip()
        elif key in ("flags", "features") and not flags:
            flags = {f for f in value.split() if f.startswith(SIMD_PREFIXES)}
    return {"machine": platform.machine(), "model": model, "cores": os.cpu_count() or 1,
            "simd": sorted(flags)}


def environment() -> dict:
    """``{"versions": versions(), "cpu": cpu()}``."""
    return {"versions": versions(), "cpu": cpu()}


def float_identity(env: dict) -> dict:
    """The part of an environment that decides the simulator's floats bit for bit: the versions
    of MuJoCo, NumPy and OpenCV, the machine and its SIMD flags (not the model name or cores)."""
    v, c = env.get("versions", {}), env.get("cpu", {})
    return {"mujoco": v.get("mujoco"), "numpy": v.get("numpy"),
            "opencv-python-headless": v.get("opencv-python-headless"),
            "machine": c.get("machine"), "simd": c.get("simd")}


def differences(recorded: dict, here: dict) -> list[str]:
    """How ``here``'s :func:`float_identity` differs from ``recorded``'s, one phrase per key."""
    a, b = float_identity(recorded), float_identity(here)
    out = []
    for key in a:
        if a[key] == b[key]:
            continue
        if key == "simd":
            only_a = sorted(set(a[key] or ()) - set(b[key] or ()))
            only_b = sorted(set(b[key] or ()) - set(a[key] or ()))
            out.append(f"SIMD flags (recorded only: {' '.join(only_a) or '-'}; here only: {' '.join(only_b) or '-'})")
        else:
            out.append(f"{key} {b[key]} (recorded with {a[key]})")
    return out


def describe(env: dict | None = None) -> str:
    """One line for a report or a benchmark's header: the versions and the CPU."""
    env = env or environment()
    v, c = env["versions"], env["cpu"]
    pkgs = ", ".join(f"{k} {v[k]}" for k in ("mujoco", "numpy", "opencv-python-headless", "torch") if k in v)
    wide = [f for f in c.get("simd", ()) if f.startswith(("avx512f", "avx2", "sve", "asimd"))]
    return (f"Python {v.get('python')}, {pkgs}; {c.get('machine')} {c.get('model')}, {c.get('cores')} cores"
            f"{', ' + ' '.join(wide) if wide else ''}")

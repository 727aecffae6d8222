"""The same tasks give the same results and BCs under every kernel this machine offers.

``kernel_probe.py`` plays fixed tasks of a maze preset, a classic-control env and an Atari
preset (with the Atari decisions forced down to the portable network, which the float32
certificate otherwise spares), and a tiny whole run of each vector env, and prints one
digest per env. Every variant below must print the same digests as the default:

- torch's own kernels: ``ATEN_CPU_CAPABILITY`` default, avx2 and avx512 where the CPU has it;
- MKL's and oneDNN's instruction sets cut to SSE4 (x86-64);
- numpy with its dispatched SIMD features off (``NPY_DISABLE_CPU_FEATURES``);
- OpenCV with its optimised code off (``cv2.setUseOptimized(False)``);
- glibc's libm without its FMA and AVX2 variants (``GLIBC_TUNABLES``, x86-64).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
from pathlib import Path

import pytest

PROBE = Path(__file__).with_name("kernel_probe.py")

pytestmark = pytest.mark.process


def _cpu_flags() -> set[str]:
    """The CPU's feature flags (Linux), empty where they cannot be read."""
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return set()
    return {f for line in text.splitlines() if line.startswith(("flags", "Features"))
            for f in line.split(":", 1)[1].split()}  # fmt: skip


def _numpy_simd() -> str:
    """numpy's dispatched SIMD targets this CPU runs, to switch off."""
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__

    return ",".join(f for f in __cpu_dispatch__ if __cpu_features__.get(f))


def variants() -> dict[str, dict[str, str]]:
    """Every kernel choice this machine offers, as environment overrides."""
    flags = _cpu_flags()
    out: dict[str, dict[str, str]] = {
        "aten-default": {"ATEN_CPU_CAPABILITY": "default"},
        "opencv-unoptimised": {"NSRES_PROBE_CV2_UNOPTIMIZED": "1"},
    }
    if "avx2" in flags:
        out["aten-avx2"] = {"ATEN_CPU_CAPABILITY": "avx2"}
    if "avx512f" in flags:
        out["aten-avx512"] = {"ATEN_CPU_CAPABILITY": "avx512"}
    if simd := _numpy_simd():
        out["numpy-no-simd"] = {"NPY_DISABLE_CPU_FEATURES": simd}
    if platform.machine() in ("x86_64", "AMD64"):
        out["mkl-onednn-sse4"] = {
            "MKL_ENABLE_INSTRUCTIONS": "SSE4_2",
            "ONEDNN_MAX_CPU_ISA": "SSE41",
        }
        out["glibc-no-fma"] = {"GLIBC_TUNABLES": "glibc.cpu.hwcaps=-AVX2,-FMA"}
    return out


def probe(extra: dict[str, str]) -> str:
    """The probe's digests with extra in its environment."""
    env = {**os.environ, **extra}
    done = subprocess.run(
        [sys.executable, str(PROBE)], env=env, capture_output=True, text=True, timeout=600
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.fixture(scope="module")
def default_digests() -> str:
    """The probe's digests with no kernel choice made."""
    out = probe({})
    assert {line.split()[0] for line in out.splitlines()} == {"maze", "cartpole", "frostbite"}
    return out


@pytest.mark.parametrize("name", sorted(variants()))
def test_every_kernel_gives_the_same_results(name: str, default_digests: str) -> None:
    assert probe(variants()[name]) == default_digests

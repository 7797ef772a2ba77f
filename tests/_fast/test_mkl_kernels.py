"""MKL's AVX2 kernels on non-Intel AVX2 CPUs: when they are chosen, that they are in place, and
that they keep results the same at every thread count (the thread governor relies on it)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys

import pytest

from td3_rl._fast.mkl_kernels import ENV, wanted

AMD = "processor : 0\nvendor_id : AuthenticAMD\nflags : fpu sse2 avx avx2 fma\n"
INTEL = "processor : 0\nvendor_id : GenuineIntel\nflags : fpu sse2 avx avx2 fma avx512f\n"


def test_chosen_on_a_non_intel_avx2_cpu_only():
    assert wanted(AMD, "x86_64", "auto") is None
    assert wanted(AMD, "x86_64", " AUTO ") is None
    assert "Intel" in wanted(INTEL, "x86_64", "auto")
    assert "AVX2" in wanted(AMD.replace(" avx2", ""), "x86_64", "auto")
    assert "FMA" in wanted(AMD.replace(" fma", ""), "x86_64", "auto")
    assert wanted(AMD, "aarch64", "auto") == "not Linux on x86-64"


def test_the_setting_turns_it_off_and_refuses_other_words():
    assert wanted(AMD, "x86_64", "off") == f"{ENV}=off"
    assert "must be 'auto' (the default) or 'off'" in wanted(AMD, "x86_64", "on")


_PROBE = """
import ctypes, json, os, sys
import td3_rl.cli  # chooses the kernels before torch loads
from td3_rl._fast import mkl_kernels
import torch
from td3_rl._fast.threads import kernels_thread_invariant
torch.manual_seed(0)
a, b = torch.randn(256, 400), torch.randn(400, 300)
err = (a @ b).double().sub(a.double() @ b.double()).abs().max().item()
check = getattr(ctypes.CDLL(None), "mkl_serv_intel_cpu_true", None)  # in the global scope only if loaded there
print(json.dumps({"active": mkl_kernels.active(), "status": mkl_kernels.status(),
    "vendor_check": None if check is None else check(), "cbwr": os.environ.get("MKL_CBWR"),
    "invariant": kernels_thread_invariant([1, 2]), "max_err": err}))
"""


def _probe(tmp_path, **env) -> dict:
    environment = {**os.environ, "XDG_CACHE_HOME": str(tmp_path / "cache"), **env}
    environment.pop("MKL_CBWR", None)
    out = subprocess.run([sys.executable, "-c", _PROBE], capture_output=True, text=True, env=environment, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.skipif(wanted() is not None, reason="this CPU keeps MKL's own kernels")
@pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None, reason="no C compiler")
def test_in_place_before_torch_loads_exact_enough_and_thread_invariant(tmp_path):
    got = _probe(tmp_path, **{ENV: "auto"})
    assert got["active"] and got["vendor_check"] == 1, got
    assert got["cbwr"] == "AVX2,STRICT" and "AVX2 kernels" in got["status"]
    assert got["invariant"], "strict mode should keep GEMM results the same at 1 and 2 threads"
    assert got["max_err"] < 1e-3  # a float32 product of 400 terms, against float64
    assert list((tmp_path / "cache" / "td3_rl").glob("mkl_avx2_*.so")), "the library is cached"


@pytest.mark.skipif(sys.platform != "linux", reason="MKL's vendor check is probed on Linux")
def test_off_leaves_mkl_alone(tmp_path):
    got = _probe(tmp_path, **{ENV: "off"})
    assert not got["active"] and got["status"] == f"MKL's own kernels: {ENV}=off"
    assert got["cbwr"] is None and got["invariant"]
    if wanted(setting="auto") is None:  # a non-Intel AVX2 CPU: MKL's own answer stands
        assert got["vendor_check"] != 1


def test_too_late_once_torch_is_loaded(monkeypatch):
    import torch  # noqa: F401 - loaded, as in every test process

    from td3_rl._fast import mkl_kernels

    monkeypatch.setattr(mkl_kernels, "_state", {"active": False, "status": "not tried"})
    monkeypatch.setattr(mkl_kernels, "wanted", lambda: None)
    assert mkl_kernels.use_avx2_kernels() == "MKL's own kernels: torch was imported first"
    assert not mkl_kernels.active()


def test_a_resume_on_other_kernels_warns_and_the_same_kernels_do_not(monkeypatch):
    from td3_rl._fast import mkl_kernels
    from td3_rl.trainers import resume

    monkeypatch.setattr(mkl_kernels, "active", lambda: True)
    with pytest.warns(UserWarning, match="written with MKL's own kernels and this process runs MKL's AVX2"):
        resume._warn_if_kernels_changed({"path": "step_100.pt"})  # a checkpoint from before the record
    with pytest.warns(UserWarning, match=f"{ENV}=off before starting"):
        resume._warn_if_kernels_changed({"path": "step_100.pt", "mkl_avx2": False})
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        resume._warn_if_kernels_changed({"path": "step_100.pt", "mkl_avx2": True})
    monkeypatch.setattr(mkl_kernels, "active", lambda: False)
    with pytest.warns(UserWarning, match=f"{ENV}=auto before starting"):
        resume._warn_if_kernels_changed({"path": "step_100.pt", "mkl_avx2": True})

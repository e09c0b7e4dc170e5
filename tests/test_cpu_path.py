"""cpu_path names the SIMD paths a process's arithmetic takes, as the environment variables that pick them set
them (the Makefile's second run of the determinism tests uses the same two)."""

import os
import subprocess
import sys

import torch

from gsrc_mav.rl.backend import cpu_path

AVX2 = {"NPY_DISABLE_CPU_FEATURES": "AVX512F AVX512CD AVX512_SKX AVX512_CLX AVX512_CNL AVX512_ICL X86_V4",
        "ATEN_CPU_CAPABILITY": "avx2"}


def _path_of(env: dict[str, str]) -> str:
    code = "from gsrc_mav.rl.backend import cpu_path; p = cpu_path(); print(p['numpy'], p['torch'])"
    return subprocess.run([sys.executable, "-c", code], env={**os.environ, **env}, capture_output=True, text=True,
                          check=True, timeout=120).stdout.split()


def test_this_process_path_is_torchs_capability_and_a_numpy_target():
    from numpy._core import _multiarray_umath as umath

    p = cpu_path()
    assert p["torch"] == torch.backends.cpu.get_cpu_capability()
    assert p["numpy"] in [*umath.__cpu_dispatch__, *umath.__cpu_baseline__]


def test_avx512_off_is_named_as_such():
    numpy_path, torch_path = _path_of(AVX2)
    assert torch_path in ("AVX2", "DEFAULT")        # capped at AVX2 (DEFAULT on a CPU without it)
    assert not numpy_path.startswith("AVX512") and numpy_path != "X86_V4"


def test_the_compiled_steps_cache_is_kept_per_capability_unless_named(monkeypatch, tmp_path):
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    from gsrc_mav.rl.backend import _cache_per_capability

    monkeypatch.delenv("TORCHINDUCTOR_CACHE_DIR", raising=False)
    _cache_per_capability()
    want = os.path.join(os.path.abspath(default_cache_dir()), torch.backends.cpu.get_cpu_capability().lower())
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == want
    monkeypatch.setenv("TORCHINDUCTOR_CACHE_DIR", str(tmp_path))
    _cache_per_capability()
    assert os.environ["TORCHINDUCTOR_CACHE_DIR"] == str(tmp_path)     # the user's folder stays

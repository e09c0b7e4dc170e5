"""The arithmetic FusedStep's gradient steps run on, as an object of one training (:class:`StepBackend`).

GSRC_MAV_STEP picks it: "compiled" (torch.compile's C++ kernels fuse the step's elementwise work and its layer norms
around the batched products, and a TTI's steps run as one call: examples/stacked_step.py, docs/deeppro.md), "eager"
(torch's operators one by one), or "auto" (the default: compiled, and eager from the step where compiling failed).
The two round differently, so a seed's training is reproducible within one backend: every backend a training ran on
is in its :attr:`StepBackend.record`, with the gradient step it ran from, and the checkpoint keeps that record.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable

import torch

from ..model.scenario import ScenarioError

STEP_BACKENDS = ("auto", "compiled", "eager")
# torch.compile's wrapper of each function, made once per process: a cache, as torch's own compiled kernels are (the
# state of a training, which backend it runs on and since when, is its StepBackend's).
_compiled_fns: dict[Callable, Callable] = {}


class StepBackendError(ScenarioError):
    """The compiled step failed where GSRC_MAV_STEP=compiled asked for it: the training stops on one line."""

    def __init__(self, message: str):
        super().__init__("GSRC_MAV_STEP", message)


def requested_step_backend() -> str:
    """GSRC_MAV_STEP's value (auto when unset); anything else is a one-line error."""
    return _checked(os.environ.get("GSRC_MAV_STEP", "auto") or "auto")


def _checked(mode: str) -> str:
    if mode not in STEP_BACKENDS:
        raise ScenarioError("GSRC_MAV_STEP", f"{mode!r} is not one of {', '.join(STEP_BACKENDS)}")
    return mode


def compile_once(fn: Callable) -> Callable:
    """``fn`` under torch.compile (the wrapper made once per process; kernels are compiled at a shape's first call)."""
    if fn not in _compiled_fns:
        import torch._dynamo.config as dynamo_config
        import torch._inductor.config as inductor_config

        # Every shape a process trains gets its own kernels; a silent fall back to eager past dynamo's limit
        # would change the rounding unannounced, so the limit is raised and hitting it is an error (which
        # StepBackend.run records as a switch or stops on).
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        dynamo_config.fail_on_recompile_limit_hit = True
        inductor_config.compile_threads = 1     # no compile pool inside reproduce's worker processes
        _cache_per_capability()
        _compiled_fns[fn] = torch.compile(fn, dynamic=False)
    return _compiled_fns[fn]


def _cache_per_capability() -> None:
    """TorchInductor's on-disk cache in a folder of torch's CPU capability, unless the user named one: a kernel
    cached by an AVX-512 process and loaded by one under ATEN_CPU_CAPABILITY=avx2 crashed it here (a general
    protection fault in the stacked step of 10 members; a fresh cache ran), so each path compiles its own."""
    from torch._inductor.runtime.cache_dir_utils import default_cache_dir

    default = os.path.abspath(default_cache_dir())
    if os.environ.get("TORCHINDUCTOR_CACHE_DIR", default) == default:
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = os.path.join(default, torch.backends.cpu.get_cpu_capability().lower())


def _floats(a) -> bool:
    return type(a) is float or (type(a) is tuple and bool(a) and all(type(x) is float for x in a))


def _first_line(e: Exception) -> str:
    text = str(e).strip()
    return f"{type(e).__name__}: {text.splitlines()[0]}" if text else type(e).__name__


class StepBackend:
    """The backend of one training's steps. ``mode``: one of :data:`STEP_BACKENDS` (None: GSRC_MAV_STEP's).

    :attr:`record` lists every backend the training ran on, ``{"backend": ..., "from_step": n}`` from gradient
    step n (0-based) on; a switch adds ``"reason"``. With "auto" a failure of the compiled step (no C++ compiler,
    dynamo's recompile limit) makes it eager from that step on, warned and recorded; with "compiled" it raises
    :class:`StepBackendError`. A failed compiled call has not run: the same step is then taken eager."""

    def __init__(self, mode: str | None = None):
        self.mode = requested_step_backend() if mode is None else _checked(mode)
        self.compiled = self.mode != "eager"      # until a failure under "auto"
        self.record: list[dict] = []

    @property
    def name(self) -> str:
        """The backend the next step runs on: compiled or eager."""
        return "compiled" if self.compiled else "eager"

    def _ran(self, at_step: int, **reason: str) -> None:
        if not self.record or self.record[-1]["backend"] != self.name:
            self.record.append({"backend": self.name, "from_step": int(at_step), **reason})

    def run(self, fn: Callable, *args, at_step: int = 0):
        """``fn(*args)`` on this backend at gradient step ``at_step``. The compiled function gets each float argument
        as a 0-d tensor and each tuple of floats (descend_steps' lambdas) as a 1-d one: a float would be a constant
        of the kernel, one kernel per value."""
        if self.compiled:
            try:
                out = compile_once(fn)(*(torch.tensor(a, dtype=torch.float32) if _floats(a) else a for a in args))
                self._ran(at_step)
                return out
            except Exception as e:     # no C++ compiler, an unsupported platform, the recompile limit
                why = _first_line(e)
                if self.mode == "compiled":
                    raise StepBackendError(f"the compiled step failed at gradient step {at_step} ({why}); "
                                           "GSRC_MAV_STEP=auto goes on eager, recorded") from None
                self.compiled = False
                warnings.warn(f"torch.compile failed at gradient step {at_step} ({why}); this training runs eager "
                              "from there, as its checkpoint records (GSRC_MAV_STEP=eager silences this)",
                              RuntimeWarning, stacklevel=3)
                self._ran(at_step, reason=why)
                return fn(*args)
        self._ran(at_step)
        return fn(*args)


def cpu_path() -> dict[str, str]:
    """The SIMD paths this process's arithmetic takes: the widest of numpy's dispatch targets that is enabled
    (X86_V4, AVX512_ICL, ...; NPY_DISABLE_CPU_FEATURES turns targets off, X86_V3 being AVX2) and torch's ATen
    capability (ATEN_CPU_CAPABILITY caps it; the compiled step's kernels follow it). The same seed trains the same
    network bit for bit on one path, another on another (docs/deeppro.md, "Seeds on two CPU paths"), so a
    training's record names its path."""
    try:
        from numpy._core import _multiarray_umath as umath
    except ImportError:      # numpy < 2
        from numpy.core import _multiarray_umath as umath
    enabled = [t for t in umath.__cpu_dispatch__ if umath.__cpu_features__.get(t)]
    numpy_path = (enabled or umath.__cpu_baseline__ or ["none"])[-1]
    return {"numpy": numpy_path, "torch": str(torch.backends.cpu.get_cpu_capability())}

"""Shared fixtures: a seeded generator, small BEV messages, and a runner for the `rsdfm` command."""

from __future__ import annotations

import io
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest

if TYPE_CHECKING:
    from rsdfm.codec import Header

# A small grid with X ≠ Y and an off-centre origin, so that a swapped axis or sign cannot pass unnoticed.
SMALL_GRID = (-12.0, 12.0, -6.0, 12.0, 0.75)  # 24 rows × 32 columns
SMALL_WINDOW = 4


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    """A run whose every collected test was skipped executed nothing: fail it as pytest fails a run that
    collected nothing (exit status 5), so that `make test-all` (CI) cannot pass without running a test."""
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    executed = reporter is not None and any(reporter.stats.get(k) for k in ("passed", "failed", "error"))
    if exitstatus == pytest.ExitCode.OK and not session.config.option.collectonly and not executed:
        session.exitstatus = pytest.ExitCode.NO_TESTS_COLLECTED


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20261212)


@pytest.fixture
def small_grid() -> tuple[float, float, float, float, float]:
    return SMALL_GRID


def _header(**overrides: Any) -> Header:
    from rsdfm import codec

    header = codec.Header(
        sender=3,
        seq=41,
        stamp_ns=1_765_000_000_123_456_789,
        pose=(12.5, -4.25, 0.7),
        altitude=61.5,
        grid=SMALL_GRID,
        window=SMALL_WINDOW,
    )
    return header.replace(**overrides)


def _tensors(rng: np.random.Generator, channels: int = 4) -> dict[str, np.ndarray]:
    spread = np.exp(rng.uniform(-3, 3, size=(channels, 1, 1))).astype(np.float32)
    offset = rng.uniform(-2, 2, size=(channels, 1, 1)).astype(np.float32)
    high = (rng.standard_normal((channels, 24, 32)).astype(np.float32) * spread + offset).astype(np.float32)
    low = (rng.standard_normal((channels, 6, 8)).astype(np.float32) * spread + offset).astype(np.float32)
    return {"high": high, "low": low}


@pytest.fixture
def message_header() -> Header:
    """The `rsdfm.codec.Header` of a message on SMALL_GRID."""
    return _header()


@pytest.fixture
def bev_tensors(rng: np.random.Generator) -> dict[str, np.ndarray]:
    """``high`` [4, 24, 32] and ``low`` [4, 6, 8] float32 maps with varied per-channel ranges."""
    return _tensors(rng)


@pytest.fixture
def make_message(
    rng: np.random.Generator,
) -> Callable[..., tuple[bytes, dict[str, np.ndarray], Header]]:
    """``make_message(quant=..., zstd_level=..., **header) -> (bytes, tensors, header)``."""
    from rsdfm import codec

    def make(quant: str = "f32", zstd_level: int = 0, **overrides: Any):
        tensors = _tensors(rng)
        header = _header(**overrides)
        return codec.encode(tensors, header, quant=quant, zstd_level=zstd_level), tensors, header

    return make


@dataclass(frozen=True)
class CliResult:
    """What one `rsdfm` run left: exit status, and the bytes it wrote to stdout and stderr."""

    returncode: int
    stdout: bytes
    stderr: bytes


@pytest.fixture
def run_rsdfm(
    capsysbinary: pytest.CaptureFixture[bytes], monkeypatch: pytest.MonkeyPatch
) -> Callable[..., CliResult]:
    """Run ``rsdfm ARGS`` in this process (no interpreter start, no torch import per call):
    ``run_rsdfm(*args, stdin=b"", cwd=None)``. Use :func:`run_rsdfm_process` where a separate process
    is the point (pipes between commands, what a fresh interpreter imports)."""
    from rsdfm.cli import main

    def run(*args: Any, stdin: bytes = b"", cwd: Any = None) -> CliResult:
        capsysbinary.readouterr()  # drop anything written before this run
        with monkeypatch.context() as patch:
            patch.setattr(sys, "stdin", io.TextIOWrapper(io.BytesIO(stdin)))
            if cwd is not None:
                patch.chdir(cwd)
            try:
                status = main([str(arg) for arg in args])
            except SystemExit as exc:  # argparse: --help, or a usage error
                status = exc.code if isinstance(exc.code, int) else 2
        captured = capsysbinary.readouterr()
        return CliResult(status, captured.out, captured.err)

    return run


@pytest.fixture
def run_rsdfm_process() -> Callable[..., subprocess.CompletedProcess[bytes]]:
    """Run ``python -m rsdfm.cli ARGS`` in a subprocess: ``run_rsdfm_process(*args, stdin=b"", cwd=None)``."""

    def run(*args: Any, stdin: bytes = b"", cwd: Any = None) -> subprocess.CompletedProcess[bytes]:
        return subprocess.run(
            [sys.executable, "-m", "rsdfm.cli", *map(str, args)],
            input=stdin,
            capture_output=True,
            cwd=cwd,
            timeout=120,
            check=False,
        )

    return run

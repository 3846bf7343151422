"""Where the compiled kernels are cached (``core._kernels._kernel_cache``).

numba raises "cannot cache function ...: no locator available" as a ``cache=True`` kernel is
defined when it can write neither beside the module (``__pycache__``) nor in the user-wide cache
(``~/.cache/numba``): an unprivileged user whose home is read-only, running a root-owned install
(the Docker image sets ``NUMBA_CACHE_DIR``; a plain ``pip install`` does not). The kernels then go
to a private folder under the temp dir, or uncached. The end-to-end checks run as ``nobody`` on a
root-owned copy of the package, so they need root and ``setpriv``.
"""

from __future__ import annotations

import os
import pwd
import shutil
import stat
import subprocess
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

import numba
import pytest

from scanclean.core import _kernels
from scanclean.core.plyio import read_ply

REPO = Path(__file__).resolve().parents[1]

# ------------------------------------------------------------------ the decisions, in-process


def test_private_folder_is_made_for_this_user_alone(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    folder = _kernels._private_cache_dir()
    assert folder == tmp_path / f"scanclean-numba-{os.getuid()}"
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert _kernels._private_cache_dir() == folder  # found again, not refused


@pytest.mark.parametrize("planted", ["writable by others", "a symlink", "a file"])
def test_private_folder_refuses_what_others_could_have_planted(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, planted: str
) -> None:
    monkeypatch.setattr(tempfile, "gettempdir", lambda: str(tmp_path))
    name = tmp_path / f"scanclean-numba-{os.getuid()}"
    if planted == "writable by others":
        name.mkdir()
        name.chmod(0o777)
    elif planted == "a symlink":
        (tmp_path / "elsewhere").mkdir(mode=0o700)
        name.symlink_to(tmp_path / "elsewhere")
    else:
        name.write_bytes(b"")
    assert _kernels._private_cache_dir() is None


def test_no_writable_folder_at_all_runs_uncached(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(numba.config, "CACHE_DIR", "")
    monkeypatch.setattr(_kernels, "_cache_problem", lambda: "no locator available")
    monkeypatch.setattr(_kernels, "_private_cache_dir", lambda: tmp_path)
    with pytest.warns(RuntimeWarning, match="no locator available; .* compiled in every process"):
        assert _kernels._kernel_cache() is False
    assert numba.config.CACHE_DIR == ""  # type: ignore[attr-defined]  # not left on the folder


def test_the_users_cache_dir_is_not_replaced(monkeypatch: pytest.MonkeyPatch) -> None:
    def not_asked() -> Path:
        raise AssertionError("the private folder was consulted")

    monkeypatch.setattr(numba.config, "CACHE_DIR", "/the/users/choice")
    monkeypatch.setattr(_kernels, "_cache_problem", lambda: "no locator available")
    monkeypatch.setattr(_kernels, "_private_cache_dir", not_asked)
    with pytest.warns(RuntimeWarning, match="set NUMBA_CACHE_DIR to a writable folder"):
        assert _kernels._kernel_cache() is False
    assert numba.config.CACHE_DIR == "/the/users/choice"  # type: ignore[attr-defined]


# ------------------------------------------------------------- as an unprivileged user, for real


def _nobody() -> int:
    try:
        return pwd.getpwnam("nobody").pw_uid
    except KeyError:
        return 65534


def _as_nobody(argv: list[str]) -> list[str]:
    """``argv`` run as ``nobody``, with no supplementary groups."""
    uid = _nobody()
    return ["setpriv", f"--reuid={uid}", f"--regid={uid}", "--clear-groups", "--", *argv]


@pytest.fixture
def sandbox() -> Iterator[dict[str, Path]]:
    """A root-owned copy of the package (``install``), a read-only home and a temp dir of
    nobody's own, in a folder nobody may enter (pytest's ``tmp_path`` is root's alone)."""
    if os.geteuid() != 0:
        pytest.skip("needs root, to run the CLI as another user")
    if shutil.which("setpriv") is None:
        pytest.skip("needs setpriv (util-linux)")
    base = Path(tempfile.mkdtemp(prefix="scanclean-kernel-cache-"))
    try:
        base.chmod(0o755)
        install = base / "install"
        install.mkdir()
        for name in ("core", "service", "scanclean"):
            shutil.copytree(
                REPO / name, install / name, symlinks=True,
                ignore=shutil.ignore_patterns("__pycache__"),
            )  # fmt: skip
        for folder, dirs, files in os.walk(install):
            for d in dirs:
                if not (Path(folder) / d).is_symlink():
                    (Path(folder) / d).chmod(0o755)  # readable, not writable, by nobody
            for f in files:
                if not (Path(folder) / f).is_symlink():
                    (Path(folder) / f).chmod(0o644)
        home = base / "home"
        home.mkdir(mode=0o555)
        home.chmod(0o555)
        tmp = base / "tmp"
        tmp.mkdir(mode=0o700)
        os.chown(tmp, _nobody(), _nobody())
        probe = subprocess.run(
            _as_nobody([sys.executable, "-c", "import numba, scipy"]),
            cwd=base, capture_output=True, text=True, timeout=120, check=False,
        )  # fmt: skip
        if probe.returncode != 0:
            pytest.skip(f"nobody cannot run {sys.executable}: {probe.stderr.strip()[-200:]}")
        yield {"base": base, "install": install, "home": home, "tmp": tmp}
    finally:
        shutil.rmtree(base, ignore_errors=True)


def _env(box: dict[str, Path]) -> dict[str, str]:
    """No cache folder chosen: numba's own search decides, and finds nothing writable."""
    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env.update(HOME=str(box["home"]), TMPDIR=str(box["tmp"]), PYTHONPATH=str(box["install"]))
    return env


@pytest.mark.slow
def test_cli_without_a_writable_cache_caches_in_the_temp_dir(sandbox: dict[str, Path]) -> None:
    out = sandbox["tmp"] / "out.ply"
    argv = [sys.executable, "-m", "scanclean", "denoise", "--example", "-o", str(out), "-q"]
    run = subprocess.run(
        _as_nobody(argv), env=_env(sandbox), cwd=sandbox["base"],
        capture_output=True, text=True, timeout=900, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    assert "RuntimeWarning" not in run.stderr
    assert read_ply(out).vertex_count > 0
    folder = sandbox["tmp"] / f"scanclean-numba-{_nobody()}"
    info = folder.lstat()
    assert (info.st_uid, stat.S_IMODE(info.st_mode)) == (_nobody(), 0o700)
    assert any(folder.rglob("_kernels.fcm_sets-*.nbi")), sorted(folder.rglob("*"))[:5]
    assert list((sandbox["install"] / "core").glob("__pycache__/*.nbi")) == []


@pytest.mark.parametrize("planted", ["someone else's", "writable by others"])
def test_a_temp_folder_others_control_is_not_used(sandbox: dict[str, Path], planted: str) -> None:
    folder = sandbox["tmp"] / f"scanclean-numba-{_nobody()}"
    folder.mkdir()
    if planted == "someone else's":
        folder.chmod(0o755)  # root's
    else:
        os.chown(folder, _nobody(), _nobody())
        folder.chmod(0o777)
    code = "from scanclean.core import _kernels; print(_kernels._CACHE, _kernels.__file__)"
    run = subprocess.run(
        _as_nobody([sys.executable, "-W", "always", "-c", code]),
        env=_env(sandbox), cwd=sandbox["base"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    cached, path = run.stdout.split()
    assert (cached, Path(path).is_relative_to(sandbox["install"])) == ("False", True)
    assert "RuntimeWarning" in run.stderr
    assert "compiled in every process" in run.stderr
    assert list(folder.iterdir()) == []

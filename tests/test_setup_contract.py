"""Review s21c: the setup contract (README "Quick start": `make demo` / `make test` create `.venv` when it
is missing and install the pinned dependencies).

The Makefile is run for real here, in a copy under tmp_path, with stand-in ``python`` and ``pip`` scripts
(so nothing is installed and each test takes well under a second). The stand-ins behave like the real
tools in the one respect that matters: ``python -m venv DIR`` makes ``DIR/bin/python`` and, unless
``--without-pip``, ``DIR/bin/pip``; ``python -m ensurepip`` adds ``pip`` beside the interpreter;
``python -m pip`` fails with "No module named pip" until pip is there. Every call is logged.
"""

from __future__ import annotations

import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.skipif(shutil.which("make") is None, reason="needs GNU make")

_PIP = """#!{exe}
import os, sys
with open(os.environ["STUB_LOG"], "a") as f:
    f.write("pip " + " ".join(sys.argv[1:]) + "\\n")
"""

_PYTHON = """#!{exe}
import os, shutil, stat, sys
from pathlib import Path

args = sys.argv[1:]
with open(os.environ["STUB_LOG"], "a") as f:
    f.write(Path(sys.argv[0]).name + " " + " ".join(args) + "\\n")
here = Path(sys.argv[0]).parent


def add_pip(bin_dir):
    pip = bin_dir / "pip"
    pip.write_text(open(os.environ["STUB_PIP"]).read())
    pip.chmod(0o755)


if args[:2] == ["-m", "venv"]:
    target = Path([a for a in args[2:] if not a.startswith("-")][-1])
    if "--clear" in args and target.exists():
        shutil.rmtree(target)
    bin_dir = target / "bin"
    bin_dir.mkdir(parents=True, exist_ok=True)
    shutil.copy(sys.argv[0], bin_dir / "python")
    (bin_dir / "python").chmod(0o755)
    if "--without-pip" not in args:
        add_pip(bin_dir)
elif args[:2] == ["-m", "ensurepip"]:
    add_pip(here)
elif args[:2] == ["-m", "pip"]:
    if not (here / "pip").exists():
        sys.exit(f"{{sys.argv[0]}}: No module named pip")
    with open(os.environ["STUB_LOG"], "a") as f:
        f.write("pip " + " ".join(args[2:]) + "\\n")
"""


def _project(tmp_path: Path) -> tuple[Path, dict[str, str]]:
    """A copy of the Makefile beside stand-in requirements, and the environment for the stand-ins."""
    proj = tmp_path / "proj"
    proj.mkdir()
    shutil.copy(REPO / "Makefile", proj / "Makefile")
    (proj / "requirements.lock").write_text("numpy==2.4.6\n")
    (proj / "pyproject.toml").write_text("[project]\nname = 'x'\n")
    tools = tmp_path / "tools"
    tools.mkdir()
    pip = tools / "pip.stub"
    pip.write_text(_PIP.format(exe=sys.executable))
    python = tools / "python3.11"
    python.write_text(_PYTHON.format(exe=sys.executable))
    python.chmod(python.stat().st_mode | stat.S_IXUSR)
    env = {**os.environ, "STUB_LOG": str(tmp_path / "calls.log"), "STUB_PIP": str(pip)}
    env.pop("MAKEFLAGS", None)
    env.pop("MFLAGS", None)
    return proj, env


def _make(proj: Path, env: dict[str, str], tmp_path: Path) -> subprocess.CompletedProcess:
    return subprocess.run(["make", "--no-print-directory", "-C", str(proj), ".venv/.installed",
                           f"PYTHON={tmp_path / 'tools' / 'python3.11'}"],
                          env=env, capture_output=True, text=True, timeout=60)


def test_a_venv_whose_creation_was_killed_before_pip_is_repaired_by_the_next_make(tmp_path):
    # `python -m venv .venv` links .venv/bin/python first and then runs ensurepip (3.7 s here): a Ctrl-C
    # or kill in those seconds leaves .venv/bin/python without .venv/bin/pip. Reproduced for real:
    #   rm -rf .venv; (setsid make .venv/.installed &); sleep 1.5; kill -TERM -- -<pgid>; make .venv/.installed
    #   -> "make: .venv/bin/pip: No such file or directory", Error 127, on this and every later make,
    # because the recipe's `test -x $(BIN)/python` takes the half-made venv as made. README: `make test`
    # creates .venv "when it is missing" and needs nothing else; a broken one is never repaired (only an
    # undocumented `make clean-venv` gets out of it).
    proj, env = _project(tmp_path)
    bin_dir = proj / ".venv" / "bin"
    bin_dir.mkdir(parents=True)
    shutil.copy(tmp_path / "tools" / "python3.11", bin_dir / "python")  # the interpreter, no pip yet
    (bin_dir / "python").chmod(0o755)

    done = _make(proj, env, tmp_path)

    assert done.returncode == 0, done.stderr.strip().splitlines()[-2:]
    log = (tmp_path / "calls.log").read_text()
    assert "install --quiet torch==2.13.0" in log and "-r requirements.lock" in log
    assert (proj / ".venv" / ".installed").is_file()


_NO_EGL_PLUGIN = '''
import moderngl


def _no_egl(*args, **kwargs):  # what glcontext raises where Mesa's libEGL is not installed
    raise Exception("libEGL.so.1 not loaded")


moderngl.create_standalone_context = _no_egl
'''


def test_make_test_skips_the_demo_test_where_there_is_no_egl_instead_of_failing(tmp_path):
    # README: "Python 3.11 and make are all a fresh machine needs"; the renderer also needs Mesa's EGL
    # (libegl1, libgl1-mesa-dri), and every renderer test takes the conftest `needs_gl` fixture to skip
    # where it is missing, except test_demo.py::test_demo_runs_and_resumes, which only importorskips
    # moderngl (a pip package, always there). Reproduced for real by hiding the library:
    #   unshare -m sh -c 'for f in /usr/lib/x86_64-linux-gnu/libEGL.so*; do mount --bind /dev/null $f; done;
    #     .venv/bin/python -m pytest -p no:xdist tests/test_demo.py tests/test_synth_render.py -rfs'
    #   -> 17 renderer tests SKIPPED "no EGL OpenGL context", test_demo_runs_and_resumes FAILED with
    #      RendererUnavailableError, so `make test` (and .ci/run) fails on such a machine.
    (tmp_path / "s21c_no_egl.py").write_text(_NO_EGL_PLUGIN)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(tmp_path), os.environ.get("PYTHONPATH")]))}
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no:xdist", "-p", "no:cacheprovider", "-p", "s21c_no_egl", "-q",
         "-rfs", "tests/test_demo.py::test_demo_runs_and_resumes"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=120,
    )
    tail = done.stdout.strip().splitlines()[-3:]
    assert "1 skipped" in done.stdout and "failed" not in done.stdout, tail

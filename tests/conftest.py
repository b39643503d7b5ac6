"""Shared test set-up.

Isolation comes first, before anything imports ``bpy``: Blender's user folders
(``BLENDER_USER_RESOURCES``) and the FACS+ cache (``FACSPLUS_CACHE_DIR``) point into a temporary
folder, so a test run never reads or writes the user's real configuration.

Two ways in:
- ``solver`` is importable as a top-level package (the repository root is on ``sys.path``): pure
  numpy/scipy/OpenCV tests need no Blender at all.
- The Blender layer is tested through Blender's own extension machinery: the fixture ``addon``
  registers the source tree as a local extension repository and enables it, so the package is
  ``bl_ext.facs_src.facsplus`` exactly as in a user's Blender (relative imports and all).
- The built extension (``extension_zip``): the linux-x64 zip made by ``scripts/build_extension.py``
  with Blender's own packager, once per session, into the scratch folder (never a stale ``dist/``
  zip). Tests that install it do so in a subprocess with its own user folder, so the installed
  package (``bl_ext.user_default.facsplus``) never meets the source-tree one in one process.
"""
from __future__ import annotations

import atexit
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
_SCRATCH = Path(tempfile.mkdtemp(prefix="facsplus_tests_"))
# Registered before anything imports bpy, so it runs after Blender's own exit handlers (atexit is
# last in, first out): a run straight through pytest, not `make test`, leaves nothing in /tmp (the
# built zips, render outputs and caches come to a few hundred MB).  FACSPLUS_KEEP_TEST_SCRATCH=1
# keeps the folder for a look after a failure.
if not os.environ.get("FACSPLUS_KEEP_TEST_SCRATCH"):
    atexit.register(shutil.rmtree, _SCRATCH, ignore_errors=True)
os.environ.setdefault("BLENDER_USER_RESOURCES", str(_SCRATCH / "blender_user"))
os.environ.setdefault("FACSPLUS_CACHE_DIR", str(_SCRATCH / "cache"))
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import pytest  # noqa: E402

ADDON_REPO_MODULE = "facs_src"
ADDON_MODULE = f"bl_ext.{ADDON_REPO_MODULE}.facsplus"


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than a few seconds (rendering, long clips)")


@pytest.fixture(scope="session")
def scratch_dir() -> Path:
    return _SCRATCH


@pytest.fixture(scope="session")
def addon():
    """The extension enabled from the source tree (``bl_ext.facs_src.facsplus``)."""
    import bpy
    import addon_utils

    # The extension's folder must be named by its id; a clone may live under any name.
    repo_dir = _SCRATCH / "extension_src_repo"
    repo_dir.mkdir(exist_ok=True)
    link = repo_dir / "facsplus"
    if not link.exists():
        link.symlink_to(ROOT, target_is_directory=True)
    prefs = bpy.context.preferences
    if not any(r.module == ADDON_REPO_MODULE for r in prefs.extensions.repos):
        prefs.extensions.repos.new(name="FACS+ source", module=ADDON_REPO_MODULE,
                                   custom_directory=str(repo_dir), source='USER')
    mod = addon_utils.enable(ADDON_MODULE, default_set=True, handle_error=None)
    assert mod is not None, "the FACS+ extension failed to enable from the source tree"
    yield mod
    addon_utils.disable(ADDON_MODULE, default_set=True)


@pytest.fixture
def empty_scene(addon):
    """An empty scene with the extension enabled (fast: keeps preferences)."""
    import bpy

    bpy.ops.wm.read_homefile(use_empty=True, use_factory_startup=True)
    yield bpy.context.scene


@pytest.fixture(scope="session")
def extension_zip(scratch_dir) -> Path:
    """``facsplus-<version>-linux_x64.zip`` built and validated from the working tree for this
    session (the wheels come from the ``wheels/`` cache, fetched once if absent)."""
    out = scratch_dir / "dist"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "build_extension.py"), "--platform", "linux-x64",
         "--output-dir", str(out), "--stage-dir", str(scratch_dir / "stage" / "facsplus"), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=900)
    assert proc.returncode == 0, f"building the extension failed:\n{proc.stdout[-4000:]}"
    zips = sorted(out.glob("facsplus-*-linux_x64.zip"))
    assert len(zips) == 1, f"expected one linux zip in {out}, found {zips}"
    return zips[0]


@pytest.fixture(scope="session")
def venv_site_packages() -> Path:
    """The site-packages folder holding this interpreter's ``bpy``."""
    import importlib.util

    spec = importlib.util.find_spec("bpy")
    assert spec is not None and spec.submodule_search_locations, "bpy is not installed"
    return Path(list(spec.submodule_search_locations)[0]).parent

"""Installing the built linux-x64 zip through Blender's own extension machinery.

Each scenario runs in a fresh Python process with its own ``BLENDER_USER_RESOURCES``, because
this pytest process may already hold the source tree as ``bl_ext.facs_src.facsplus`` (the
``addon`` fixture): two import paths of one add-on in one process would register its classes
twice. The child writes what it observed as JSON; the assertions live here.

1. ``cycle``: ``bpy.ops.extensions.package_install_files(repo="user_default",
   enable_on_install=True)``; the FACS+ operators (``facsplus.*``) and panels (``FACSPLUS_PT_*``)
   are registered; then disable and re-enable twice: every disable leaves exactly the state from
   before the install (no class, operator, RNA property or bundled wheel left, the ``facsplus``
   command line id free again), every enable restores exactly the first enabled state.
2. ``isolated``: the interpreter runs with ``-I -S`` and a ``sys.path`` of the standard library
   plus a folder of symlinks to bpy and numpy only. OpenCV, scipy and scikit-image are shown
   NOT importable; the installed extension is enabled, and its placement
   (``solver.placement.detect_landmarks`` + ``fit_face``) runs on a photograph that ships inside
   the bundled scikit-image wheel, with every third-party module loaded from the bundled wheels.
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

PKG = "bl_ext.user_default.facsplus"
MARK = "@@facsplus-step "

# Shared by both children: what FACS+ has registered in Blender right now.
_COMMON = textwrap.dedent(r'''
    import json, os, sys, time, importlib, importlib.util
    PKG = "bl_ext.user_default.facsplus"
    MARK = "@@facsplus-step "
    USER = os.environ["BLENDER_USER_RESOURCES"]
    SITE = os.path.join(USER, "extensions", ".local", "lib",
                        "python%d.%d" % sys.version_info[:2], "site-packages")

    def step(name):
        # Markers split the child's stderr (where Blender's C code prints) into steps.
        sys.stdout.flush(); sys.stderr.write("\n" + MARK + name + "\n"); sys.stderr.flush()

    def facsplus_state():
        import bpy
        types, ops, panels, props = [], [], [], []
        for name in dir(bpy.types):
            cls = getattr(bpy.types, name, None)
            if not isinstance(cls, type):
                continue
            mod = getattr(cls, "__module__", "") or ""
            if name.upper().startswith("FACSPLUS") or mod.startswith(PKG):
                types.append(name)
                if issubclass(cls, bpy.types.Operator):
                    ops.append([name, cls.bl_idname, mod])
                if issubclass(cls, bpy.types.Panel):
                    panels.append([name, getattr(cls, "bl_space_type", ""), mod])
            if issubclass(cls, bpy.types.ID):
                for p in cls.bl_rna.properties:
                    if "facsplus" in p.identifier.lower():
                        props.append(name + "." + p.identifier)
        handlers = sorted(f"{kind}:{f.__name__}" for kind in dir(bpy.app.handlers)
                          if isinstance(getattr(bpy.app.handlers, kind), list)
                          for f in getattr(bpy.app.handlers, kind)
                          if (getattr(f, "__module__", "") or "").startswith(PKG))
        return {
            "types": sorted(types), "operators": sorted(ops), "panels": sorted(panels),
            "rna_props": sorted(props), "handlers": handlers,
            "ops_namespace": sorted(dir(bpy.ops.facsplus)),
            "enabled": PKG in bpy.context.preferences.addons,
            "site_packages": sorted(os.listdir(SITE)) if os.path.isdir(SITE) else [],
        }

    def probe_cli(name):
        """Register and drop a 'facsplus' command: Blender warns on stderr if the id is taken."""
        import bpy
        step("cli-probe-" + name)
        h = bpy.utils.register_cli_command("facsplus", lambda argv: 0)
        bpy.utils.unregister_cli_command(h)
        step("after-cli-probe-" + name)
''')

_CYCLE = _COMMON + textwrap.dedent(r'''
    zip_path, out_path = sys.argv[1], sys.argv[2]
    import bpy, addon_utils
    report = {"states": {}, "times": {}}
    report["states"]["before"] = facsplus_state()
    # Self-check of the probe: with the id taken, Blender must warn (the parent checks it does).
    step("cli-selfcheck")
    h1 = bpy.utils.register_cli_command("facsplus", lambda argv: 0)
    h2 = bpy.utils.register_cli_command("facsplus", lambda argv: 0)
    bpy.utils.unregister_cli_command(h2); bpy.utils.unregister_cli_command(h1)
    step("install")
    t = time.perf_counter()
    result = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=True)
    report["times"]["install"] = time.perf_counter() - t
    report["install_result"] = sorted(result)
    mod = sys.modules.get(PKG)
    report["module_file"] = getattr(mod, "__file__", None)
    report["has_cli"] = importlib.util.find_spec(PKG + ".cli") is not None
    report["states"]["enabled-0"] = facsplus_state()
    probe_cli("enabled-0")
    for i in (1, 2):
        step("disable-%d" % i)
        t = time.perf_counter()
        addon_utils.disable(PKG, default_set=True, handle_error=None)
        report["times"]["disable-%d" % i] = time.perf_counter() - t
        report["states"]["disabled-%d" % i] = facsplus_state()
        probe_cli("disabled-%d" % i)
        step("enable-%d" % i)
        t = time.perf_counter()
        mod = addon_utils.enable(PKG, default_set=True, handle_error=None)
        report["times"]["enable-%d" % i] = time.perf_counter() - t
        report["enable_returned_%d" % i] = getattr(mod, "__name__", None)
        report["states"]["enabled-%d" % i] = facsplus_state()
        probe_cli("enabled-%d" % i)
    step("end")
    with open(out_path, "w") as fh:
        json.dump(report, fh)
''')

_ISOLATED = _COMMON + textwrap.dedent(r'''
    only_dir, zip_path, out_path, venv_site = sys.argv[1:5]
    sys.path.insert(0, only_dir)
    THIRD_PARTY = ("cv2", "scipy", "skimage", "PIL", "networkx", "imageio", "tifffile", "lazy_loader")
    report = {"sys_path": list(sys.path), "no_site": sys.flags.no_site, "isolated": sys.flags.isolated}
    report["importable_at_start"] = [m for m in THIRD_PARTY if importlib.util.find_spec(m)]
    import bpy, addon_utils, numpy
    report["importable_after_bpy"] = [m for m in THIRD_PARTY if importlib.util.find_spec(m)]
    report["bpy_file"], report["numpy_file"] = bpy.__file__, numpy.__file__
    result = bpy.ops.extensions.package_install_files(
        filepath=zip_path, repo="user_default", enable_on_install=False)
    report["install_result"] = sorted(result)
    report["importable_installed_not_enabled"] = [m for m in THIRD_PARTY if importlib.util.find_spec(m)]
    mod = addon_utils.enable(PKG, default_set=True, handle_error=None)
    report["enabled"] = getattr(mod, "__name__", None)
    report["origins"] = {m: (importlib.util.find_spec(m).origin if importlib.util.find_spec(m) else None)
                         for m in THIRD_PARTY}
    def placement_run():
        import cv2
        from skimage import data
        placement = importlib.import_module(PKG + ".solver.placement")
        facemodel = importlib.import_module(PKG + ".solver.facemodel")
        actuators = importlib.import_module(PKG + ".solver.actuators")
        report["placement_file"] = placement.__file__
        rgb = data.astronaut()                      # a photograph inside the bundled skimage wheel
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        h, w = gray.shape
        lms = placement.detect_landmarks(gray)
        model = facemodel.generic_face()
        fit = placement.fit_face(model, lms, (w, h), frame=0)
        names = list(actuators.LANDMARK_NAMES)
        idx = [model.landmarks[n] for n in names]
        proj = fit.project(fit.vertices)
        target = [lms[n] for n in names]
        err = numpy.hypot(*(proj[idx] - numpy.asarray(target, float)).T)
        report["landmarks"] = {n: [float(v) for v in lms[n]] for n in names}
        report["landmark_error_px"] = [float(e) for e in err]
        report["projected_finite"] = bool(numpy.isfinite(proj).all())
        report["projected_bbox"] = [float(proj[:, 0].min()), float(proj[:, 1].min()),
                                    float(proj[:, 0].max()), float(proj[:, 1].max())]
        report["image_size"] = [w, h]

    try:
        placement_run()
    except Exception:
        import traceback
        report["placement_error"] = traceback.format_exc()
    import cv2, scipy, skimage
    report["loaded_origins"] = {m: sys.modules[m].__file__ for m in ("cv2", "scipy", "skimage")}
    report["leaked_from_venv"] = sorted(
        name for name, m in list(sys.modules.items())
        if (getattr(m, "__file__", None) or "").startswith(venv_site))
    with open(out_path, "w") as fh:
        json.dump(report, fh)
''')


def _child_env(user_dir: Path, scratch: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env["BLENDER_USER_RESOURCES"] = str(user_dir)
    env["FACSPLUS_CACHE_DIR"] = str(scratch / "cache")
    return env


def _run_child(args: list[str], out: Path, env: dict, what: str) -> tuple[dict, str]:
    proc = subprocess.run(args, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, timeout=600)
    log = f"--- stdout ---\n{proc.stdout[-3000:]}\n--- stderr ---\n{proc.stderr[-5000:]}"
    assert proc.returncode == 0 and out.is_file(), \
        f"the {what} child failed (exit {proc.returncode}):\n{log}"
    return json.loads(out.read_text()), proc.stderr


def _stderr_steps(stderr: str) -> dict[str, str]:
    steps, name = {}, "start"
    for line in stderr.splitlines():
        if line.startswith(MARK):
            name = line[len(MARK):].strip()
            steps.setdefault(name, "")
        else:
            steps[name] = steps.get(name, "") + line + "\n"
    return steps


@pytest.fixture(scope="module")
def cycle(extension_zip, tmp_path_factory):
    """Install with enable, then disable/enable twice, in a fresh process and user folder."""
    base = tmp_path_factory.mktemp("install_cycle")
    out = base / "report.json"
    report, stderr = _run_child([sys.executable, "-c", _CYCLE, str(extension_zip), str(out)], out,
                                _child_env(base / "user", base), "install/enable/disable")
    return report, _stderr_steps(stderr), base / "user"


@pytest.fixture(scope="module")
def isolated(extension_zip, tmp_path_factory, venv_site_packages):
    """The installed extension used from an interpreter that sees only bpy and numpy."""
    base = tmp_path_factory.mktemp("install_isolated")
    only = base / "only_bpy_numpy"
    only.mkdir()
    for name in ("bpy", "numpy", "numpy.libs"):   # numpy.libs: numpy's bundled OpenBLAS
        src = venv_site_packages / name
        if src.exists():
            (only / name).symlink_to(src, target_is_directory=True)
    out = base / "report.json"
    # -I: no PYTHON* variables, no user site, no script folder; -S: no site-packages at all.
    args = [sys.executable, "-I", "-S", "-c", _ISOLATED,
            str(only), str(extension_zip), str(out), str(venv_site_packages) + os.sep]
    report, _ = _run_child(args, out, _child_env(base / "user", base), "isolated placement")
    report["_user"] = str(base / "user")
    report["_only"] = str(only)
    return report


@pytest.mark.slow
def test_install_registers_operators_and_panels(cycle):
    report, _, user = cycle
    assert report["install_result"] == ["FINISHED"]
    assert report["module_file"] == str(user / "extensions" / "user_default" / "facsplus" / "__init__.py")
    before, on = report["states"]["before"], report["states"]["enabled-0"]
    assert before["types"] == [] and before["ops_namespace"] == [] and not before["enabled"]
    assert on["enabled"]
    assert on["operators"], "no FACS+ operator is registered after installing the extension"
    assert on["panels"], "no FACS+ panel is registered after installing the extension"
    for name, idname, module in on["operators"]:
        assert idname.startswith("facsplus."), (name, idname)
        assert name.startswith("FACSPLUS_OT_"), name
        assert module.startswith(PKG), (name, module)
    for name, _space, module in on["panels"]:
        assert name.startswith("FACSPLUS_PT_"), name
        assert module.startswith(PKG), (name, module)
    assert sorted(i.split(".", 1)[1] for _, i, _ in on["operators"]) == on["ops_namespace"]


@pytest.mark.slow
def test_disable_and_reenable_twice_leaves_nothing_behind(cycle):
    report, _, _ = cycle
    states = report["states"]
    before, first = states["before"], states["enabled-0"]
    assert first["handlers"] == ["load_post:reset_run_state"] and before["handlers"] == []
    for i in (1, 2):
        off, on = states[f"disabled-{i}"], states[f"enabled-{i}"]
        assert not off["enabled"] and on["enabled"]
        for key in ("types", "operators", "panels", "rna_props", "ops_namespace", "handlers"):
            assert off[key] == before[key], f"disable #{i} left {key}: {off[key]}"
            assert on[key] == first[key], f"enable #{i} changed {key}: {on[key]} != {first[key]}"
        assert report[f"enable_returned_{i}"] == PKG


@pytest.mark.slow
def test_bundled_wheels_follow_disable_and_enable(cycle):
    report, _, _ = cycle
    states = report["states"]
    assert states["before"]["site_packages"] == []
    first = states["enabled-0"]["site_packages"]
    for pkg in ("cv2", "scipy", "skimage", "PIL", "networkx", "imageio", "tifffile", "lazy_loader"):
        assert pkg in first, f"bundled {pkg} not unpacked on enable: {first}"
    assert not any(n.lower().startswith("numpy") for n in first), "numpy must never be bundled"
    for i in (1, 2):
        assert states[f"disabled-{i}"]["site_packages"] == [], f"disable #{i} left wheels behind"
        assert states[f"enabled-{i}"]["site_packages"] == first, f"enable #{i} did not restore the wheels"


@pytest.mark.slow
def test_cli_command_id_is_released_on_disable(cycle):
    report, steps, _ = cycle
    dup = "registered duplicate command"
    # The probe can see a taken id at all: registering it twice must warn.
    assert dup in steps["cli-selfcheck"], steps.get("cli-selfcheck")
    for i in (1, 2):
        assert dup not in steps[f"cli-probe-disabled-{i}"], \
            f"after disable #{i} the 'facsplus' command is still registered"
    for i in (0, 1, 2):
        taken = dup in steps[f"cli-probe-enabled-{i}"]
        assert taken == report["has_cli"], \
            f"enabled #{i}: 'facsplus' command registered={taken}, package has cli.py={report['has_cli']}"
    for name, text in steps.items():
        assert "Traceback" not in text, f"{name}:\n{text}"


@pytest.mark.slow
def test_isolated_interpreter_sees_only_bpy_and_numpy(isolated, venv_site_packages):
    assert isolated["isolated"] == 1 and isolated["no_site"] == 1
    for p in isolated["sys_path"]:
        assert "site-packages" not in p, f"a site-packages folder is on the child's sys.path: {p}"
    assert isolated["_only"] in isolated["sys_path"]
    # bpy and numpy (Blender's own, never bundled) come through the symlink folder.
    for key in ("bpy_file", "numpy_file"):
        assert isolated[key].startswith(isolated["_only"] + os.sep), isolated[key]
    # Before the extension is enabled, none of the bundled packages can be imported.
    assert isolated["importable_at_start"] == []
    assert isolated["importable_after_bpy"] == []
    assert isolated["install_result"] == ["FINISHED"]
    assert isolated["importable_installed_not_enabled"] == []
    assert isolated["enabled"] == PKG


@pytest.mark.slow
def test_placement_runs_on_the_bundled_wheels(isolated):
    assert "placement_error" not in isolated, isolated.get("placement_error")
    site = str(Path(isolated["_user"]) / "extensions" / ".local")
    for name, origin in isolated["origins"].items():
        assert origin and origin.startswith(site), f"{name} does not come from the bundled wheels: {origin}"
    for name, origin in isolated["loaded_origins"].items():
        assert origin.startswith(site), f"{name} was loaded from {origin}"
    assert isolated["leaked_from_venv"] == [], "modules loaded from the venv's site-packages"
    ext = str(Path(isolated["_user"]) / "extensions" / "user_default" / "facsplus")
    assert isolated["placement_file"].startswith(ext + os.sep)
    # The placement's own contract: landmark vertices land within 1 px of the detected targets.
    w, h = isolated["image_size"]
    assert len(isolated["landmarks"]) == 14
    for name, (x, y) in isolated["landmarks"].items():
        assert 0 <= x < w and 0 <= y < h, (name, x, y)
    assert max(isolated["landmark_error_px"]) < 1.0, isolated["landmark_error_px"]
    assert isolated["projected_finite"]
    x0, y0, x1, y1 = isolated["projected_bbox"]
    assert 0.05 * w < x1 - x0 < 1.5 * w and 0.05 * h < y1 - y0 < 1.5 * h, isolated["projected_bbox"]


def _fake_tools(bin_dir: Path, missing: tuple[str, ...]) -> None:
    """A dpkg-query that reports ``missing`` as not installed, and an empty ldconfig cache."""
    bin_dir.mkdir()
    cases = "|".join(missing) or "__none__"
    (bin_dir / "dpkg-query").write_text(
        "#!/bin/sh\nfor a in \"$@\"; do last=\"$a\"; done\n"
        f"case \"$last\" in {cases}) exit 1;; esac\nprintf 'install ok installed'\n")
    (bin_dir / "ldconfig").write_text("#!/bin/sh\necho '0 libs found in cache'\n")
    for f in bin_dir.iterdir():
        f.chmod(0o755)


@pytest.mark.parametrize("missing", [(), ("libxi6", "libegl-mesa0"), ("libgl1-mesa-dri",)])
def test_check_prereqs_prints_one_install_line(tmp_path, missing):
    root = Path(__file__).resolve().parents[1]
    _fake_tools(tmp_path / "bin", missing)
    env = dict(os.environ, PATH=f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}",
               PYTHON=sys.executable)
    proc = subprocess.run(["bash", str(root / "scripts" / "check_prereqs.sh")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=60)
    if not missing:
        assert proc.returncode == 0 and proc.stdout.startswith("check_prereqs: ok"), (proc.stdout, proc.stderr)
        assert "apt-get" not in proc.stdout + proc.stderr
        return
    assert proc.returncode == 1
    assert proc.stdout.splitlines() == [f"sudo apt-get install -y {' '.join(missing)}"], proc.stdout


def test_check_prereqs_wants_python_311(tmp_path):
    root = Path(__file__).resolve().parents[1]
    _fake_tools(tmp_path / "bin", ())
    env = dict(os.environ, PATH=f"{tmp_path / 'bin'}{os.pathsep}{os.environ['PATH']}",
               PYTHON=str(tmp_path / "no-such-python3.11"))
    proc = subprocess.run(["bash", str(root / "scripts" / "check_prereqs.sh")], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, timeout=60)
    assert proc.returncode == 1
    assert proc.stdout.splitlines() == ["sudo apt-get install -y python3.11 python3.11-venv"]

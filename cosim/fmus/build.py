"""Build the project's FMUs (PendulumPlant, RNFCController) with pythonfmu.

Each FMU bundles

* a copy of ``fmu_src`` (plus the adapters' shared ``fmu_common.fmi_base`` module) under a package
  name unique per FMU and per source version, ``rnfc_<kind>_src_<hash8>``;
* the adapter, with its imports rewritten to that package, inside the package;
* a one-class slave module under a unique name ``rnfc_<kind>_<hash8>.py`` that subclasses
  the adapter's class;
* ``resources/build-info.json``: the source hash, the project and pythonfmu versions and
  the GUID (also in the modelDescription: ``guid``, ``version``, ``generationTool``);
* a linux64 binary of our own, ``fmu_launcher/launcher.c`` compiled with the system C compiler
  (``cc``), with pythonfmu's wrapper next to it as ``<model>_pythonfmu.so``: in a Python host
  the launcher forwards every call to that wrapper, in any other host it runs the model in a
  worker process (``resources/rnfc_fmu_worker.py``, a copy of ``fmu_launcher/worker.py``) with
  the interpreter named in ``resources/worker-python.txt``. pythonfmu's win64 binary is kept.

All FMUs in one process share ``sys.modules``; the unique names keep two FMUs, or two
versions of one FMU, from silently running each other's code, and the slave checks at
instantiate that the code it runs is its own bundle's.

The source hash covers every file that goes into the FMU (the launcher's C sources and the
worker included) plus this module, the project version and the pythonfmu version. A build
whose hash matches the FMU already in the output folder is skipped; pythonfmu's own GUIDs
change on every build, so the FMU file itself is never compared. The worker interpreter is
not part of the hash (it is no source), but a build with another interpreter is not skipped.
"""
from __future__ import annotations

import ast
import copy
import hashlib
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
import zipfile
from dataclasses import dataclass
from pathlib import Path

from .. import __version__

__all__ = ["FmuSpec", "FMU_SPECS", "build_fmus", "build_fmu", "source_hash", "read_build_info",
           "compile_launcher", "check_worker_python"]

logger = logging.getLogger(__name__)

BUILD_INFO_FILE = "build-info.json"
_BUILD_INFO_LINE = re.compile(r"^BUILD_INFO = None\s*$", re.MULTILINE)
_SHARED_PACKAGE = "fmu_common"
_SHARED_MODULE = "fmi_base"
#: the launcher's files, in fmu_launcher/ (all of them go into the source hash)
_LAUNCHER_SOURCES = ("launcher.c", "protocol.h", "fmi2_types.h", "worker.py")
#: names inside the FMU (fmu_launcher/launcher.c looks for them)
WORKER_SCRIPT = "rnfc_fmu_worker.py"
WORKER_PYTHON_FILE = "worker-python.txt"
#: what the worker imports besides the standard library and the FMU's own bundled pythonfmu
#: (fmu_launcher/worker.py checks the same)
_WORKER_MODULES = ("numpy", "scipy", "scipy.integrate")


@dataclass(frozen=True)
class FmuSpec:
    """What one FMU is made of.

    Parameters
    ----------
    model : str
        Slave class name = modelName = modelIdentifier.
    adapter_package : str
        Package holding the adapter module (``plant_fmu`` or ``controller_fmu``).
    adapter_module : str
        Adapter module file name inside it.
    prefix : str
        Start of the generated names (``rnfc_plant`` -> ``rnfc_plant_src_<hash8>``).
    """

    model: str
    adapter_package: str
    adapter_module: str
    prefix: str


FMU_SPECS = (
    FmuSpec("PendulumPlant", "plant_fmu", "pendulum_plant.py", "rnfc_plant"),
    FmuSpec("RNFCController", "controller_fmu", "rnfc_controller.py", "rnfc_controller"),
)


def _package_dir(name: str) -> Path:
    module = __import__(name)
    return Path(module.__file__).resolve().parent


def _python_files(folder: Path) -> list[Path]:
    return sorted(
        path for path in folder.rglob("*.py")
        if "__pycache__" not in path.relative_to(folder).parts
    )


def _not_python_sources(directory: str, names: list[str]) -> list[str]:
    """`shutil.copytree` ignore function: skip caches and every file that is not ``*.py``."""
    return [name for name in names
            if name == "__pycache__" or (not name.endswith(".py") and not Path(directory, name).is_dir())]


def _sources(spec: FmuSpec) -> dict[str, Path]:
    """Logical name -> file of everything that determines the FMU's behaviour."""
    fmu_src = _package_dir("fmu_src")
    files = {f"fmu_src/{p.relative_to(fmu_src).as_posix()}": p for p in _python_files(fmu_src)}
    files[f"{_SHARED_PACKAGE}/{_SHARED_MODULE}.py"] = _package_dir(_SHARED_PACKAGE) / f"{_SHARED_MODULE}.py"
    files[f"{spec.adapter_package}/{spec.adapter_module}"] = (
        _package_dir(spec.adapter_package) / spec.adapter_module
    )
    launcher = _package_dir("fmu_launcher")
    for name in _LAUNCHER_SOURCES:
        files[f"fmu_launcher/{name}"] = launcher / name
    files["cosim/fmus/build.py"] = Path(__file__).resolve()
    return files


def _pythonfmu_version() -> str:
    from pythonfmu._version import __version__ as version
    return version


def source_hash(spec: FmuSpec) -> tuple[str, dict[str, str]]:
    """SHA-256 of the FMU's sources and tool versions.

    Returns
    -------
    digest : str
        Hex digest over all files (by logical name), the project and pythonfmu versions.
    files : dict of str to str
        Logical file name -> hex SHA-256 of its bytes.
    """
    digest = hashlib.sha256()
    files = {}
    for name, path in sorted(_sources(spec).items()):
        data = path.read_bytes()
        files[name] = hashlib.sha256(data).hexdigest()
        digest.update(name.encode() + b"\0" + files[name].encode() + b"\0")
    digest.update(f"rnfc-cosim={__version__}\0pythonfmu={_pythonfmu_version()}\0model={spec.model}".encode())
    return digest.hexdigest(), files


def read_build_info(fmu_path: Path) -> dict | None:
    """The ``resources/build-info.json`` of an FMU, or None if absent or unreadable."""
    try:
        with zipfile.ZipFile(fmu_path) as archive:
            return json.loads(archive.read(f"resources/{BUILD_INFO_FILE}").decode("utf-8"))
    except (OSError, KeyError, ValueError, zipfile.BadZipFile):
        return None


def _generate_slave(adapter_source: str, *, package: str, adapter_package: str, info: dict) -> str:
    """Rewrite the adapter's imports to the bundle package and fill in BUILD_INFO."""
    text = re.sub(r"^(\s*)from fmu_src(?=[.\s])", rf"\1from {package}", adapter_source, flags=re.MULTILINE)
    text = re.sub(
        rf"^(\s*)from {_SHARED_PACKAGE}\.{_SHARED_MODULE}(?=\s)",
        rf"\1from {package}.{_SHARED_MODULE}",
        text,
        flags=re.MULTILINE,
    )
    text, count = _BUILD_INFO_LINE.subn(f"BUILD_INFO = {info!r}", text)
    if count != 1:
        raise RuntimeError(f"the {adapter_package} adapter must contain exactly one line 'BUILD_INFO = None'")
    # nothing may still import the unbundled packages: it would run code outside the FMU
    for node in ast.walk(ast.parse(text)):
        names = []
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        for name in names:
            if name.split(".")[0] in ("fmu_src", _SHARED_PACKAGE, "plant_fmu", "controller_fmu", "cosim"):
                raise RuntimeError(
                    f"the {adapter_package} adapter imports {name!r} in a form the build cannot "
                    "rewrite; use 'from fmu_src.<module> import ...'"
                )
    return text


def compile_launcher(out_file: Path) -> Path:
    """Compile ``fmu_launcher/launcher.c`` into the shared library `out_file` with ``cc``.

    Raises
    ------
    RuntimeError
        No C compiler on PATH (Debian: ``apt-get install gcc``), or the compilation failed.
    """
    compiler = shutil.which(os.environ.get("CC") or "cc")
    if compiler is None:
        raise RuntimeError(
            "no C compiler: 'cc' is not on PATH; the FMUs' linux64 launcher needs one "
            "(Debian/Ubuntu: apt-get install gcc)"
        )
    source = _package_dir("fmu_launcher") / "launcher.c"
    command = [compiler, "-std=c11", "-O2", "-Wall", "-fPIC", "-shared", "-fvisibility=hidden",
               # no undefined symbols: the launcher must never need libpython from the host;
               # nodelete: stays loaded after dlclose (fmpy unloads at freeInstance) like pythonfmu's
               # wrapper, so the adapters' atexit reset still finds it (fmu_common/fmi_base.py)
               "-Wl,--no-undefined", "-Wl,-z,nodelete", "-o", str(out_file), str(source), "-ldl", "-lpthread"]
    try:
        completed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RuntimeError(f"compiling {source.name} with {compiler} failed: {exc}") from None
    if completed.returncode != 0:
        detail = " ".join(completed.stderr.split())[:500]
        raise RuntimeError(f"compiling {source.name} with {compiler} failed (exit {completed.returncode}): {detail}")
    return out_file


def check_worker_python(python: str | os.PathLike) -> str:
    """The absolute path of `python` if it can run the FMUs' worker, else RuntimeError.

    The path is made absolute but symbolic links are kept: a virtual environment's
    ``bin/python`` is a link, and resolving it would leave the environment.
    """
    path = os.path.abspath(os.fspath(python))
    if not (os.path.isfile(path) and os.access(path, os.X_OK)):
        raise RuntimeError(f"--python {python}: no executable file there")
    probe = ("import sys; assert sys.version_info >= (3, 10), 'Python >= 3.10 needed, this is ' + sys.version; "
             + "; ".join(f"import {name}" for name in _WORKER_MODULES))
    try:
        completed = subprocess.run([path, "-c", probe], capture_output=True, text=True, timeout=300)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise RuntimeError(f"--python {python}: cannot run it: {exc}") from None
    if completed.returncode != 0:
        lines = completed.stderr.strip().splitlines() or [f"exit status {completed.returncode}"]
        raise RuntimeError(f"--python {python} cannot run the FMUs' worker "
                           f"(it needs numpy and scipy): {lines[-1]}")
    return path


def _add_launcher(fmu: Path, *, model: str, launcher: Path, python: str) -> None:
    """Rewrite the zip `fmu`: pythonfmu's linux64 wrapper becomes ``<model>_pythonfmu.so``,
    the launcher takes its place, and the worker and its interpreter go into resources."""
    binary = f"binaries/linux64/{model}.so"
    rewritten = fmu.with_name(fmu.name + ".tmp")
    with zipfile.ZipFile(fmu) as source, zipfile.ZipFile(rewritten, "w", zipfile.ZIP_DEFLATED) as target:
        names = source.namelist()
        if binary not in names:
            raise RuntimeError(f"pythonfmu wrote no {binary} into {fmu.name}")
        for info in source.infolist():
            data = source.read(info)
            if info.filename == binary:  # same entry (permission bits included), another name
                info = copy.copy(info)
                info.filename = f"binaries/linux64/{model}_pythonfmu.so"
            target.writestr(info, data, compress_type=zipfile.ZIP_DEFLATED)
        target.write(launcher, binary)
        target.write(_package_dir("fmu_launcher") / "worker.py", f"resources/{WORKER_SCRIPT}")
        entry = zipfile.ZipInfo(f"resources/{WORKER_PYTHON_FILE}", date_time=time.localtime()[:6])
        entry.external_attr = 0o100644 << 16  # a regular file, readable by all, like the others
        target.writestr(entry, python + "\n", compress_type=zipfile.ZIP_DEFLATED)
    os.replace(rewritten, fmu)


def _forget_modules(*names: str) -> None:
    for key in list(sys.modules):
        if any(key == name or key.startswith(name + ".") for name in names):
            del sys.modules[key]


def build_fmu(spec: FmuSpec, out_dir: Path, *, force: bool = False, python: str | None = None,
              launcher: Path | None = None) -> Path:
    """Build one FMU into ``out_dir/<model>.fmu`` unless an identical build is there.

    Parameters
    ----------
    spec : FmuSpec
    out_dir : Path
        Output folder (created if missing).
    force : bool
        Rebuild even when the source hash is unchanged.
    python : str, optional
        Absolute path of the interpreter the FMU's worker process runs in hosts that are
        not Python (default: ``sys.executable``; see `check_worker_python`).
    launcher : Path, optional
        An already compiled launcher (`compile_launcher`); compiled here when None.

    Returns
    -------
    Path
        The FMU file.
    """
    from pythonfmu.builder import FmuBuilder

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / f"{spec.model}.fmu"
    digest, files = source_hash(spec)
    python = python if python is not None else os.path.abspath(sys.executable)
    if not force and target.exists():
        existing = read_build_info(target)
        if (existing is not None and existing.get("source_hash") == digest
                and existing.get("worker_python") == python):
            logger.info("%s is up to date (source sha256 %s)", target, digest[:12])
            return target

    short = digest[:8]
    package = f"{spec.prefix}_src_{short}"
    module = f"{spec.prefix}_{short}"
    info = {
        "model": spec.model,
        "source_hash": digest,
        "guid": str(uuid.uuid5(uuid.NAMESPACE_URL, f"rnfc-cosim:{spec.model}:{digest}")),
        "project_version": __version__,
        "pythonfmu_version": _pythonfmu_version(),
        "package": package,
        "module": module,
    }
    sources = _sources(spec)
    adapter = sources[f"{spec.adapter_package}/{spec.adapter_module}"].read_text(encoding="utf-8")
    slave_text = _generate_slave(adapter, package=package, adapter_package=spec.adapter_package, info=info)

    with tempfile.TemporaryDirectory(prefix=f".{spec.prefix}-", dir=out_dir) as staging_name:
        staging = Path(staging_name)
        bundle = staging / package
        # exactly the files that the source hash covers (_python_files): nothing unhashed ships
        shutil.copytree(_package_dir("fmu_src"), bundle, ignore=_not_python_sources)
        if (bundle / f"{_SHARED_MODULE}.py").exists():
            raise RuntimeError(f"fmu_src must not contain a module named {_SHARED_MODULE!r}")
        shutil.copy2(sources[f"{_SHARED_PACKAGE}/{_SHARED_MODULE}.py"], bundle / f"{_SHARED_MODULE}.py")
        # The adapter goes into the bundle; the slave module only imports its class. pythonfmu
        # 0.7.0 re-executes the slave module on every instantiate and leaks the classes it
        # finds (findClass never releases the MRO list) and what it compiles, so that module
        # must stay tiny and define no class (docs/loading-and-limits.md).
        adapter_name = Path(spec.adapter_module).stem
        (bundle / f"{adapter_name}.py").write_text(slave_text, encoding="utf-8")
        script = staging / f"{module}.py"
        script.write_text(
            f'"""FMI slave module of {spec.model} (generated by cosim.fmus.build; source sha256 {digest})."""\n'
            "import ctypes as _ctypes\n\n"
            f"from {package}.{adapter_name} import {spec.model}\n\n"
            "# pythonfmu 0.7.0 compiles and runs this code again on every instantiate, keeps what it\n"
            "# compiled and every class it finds here (findClass never releases their MRO list),\n"
            "# and releases a borrowed reference to this module's dict. So the class is imported,\n"
            "# never defined here, the code stays two statements, and the reference is taken here.\n"
            "_ctypes.pythonapi.Py_IncRef(_ctypes.py_object(globals()))\n",
            encoding="utf-8",
        )
        (staging / BUILD_INFO_FILE).write_text(
            json.dumps({**info, "files": files, "worker_python": python}, indent=2, sort_keys=True) + "\n",
            encoding="utf-8",
        )
        if launcher is None:
            launcher = compile_launcher(staging / "launcher.so")
        built_dir = staging / "out"
        saved_path = list(sys.path)
        try:
            built = FmuBuilder.build_FMU(
                script,
                dest=built_dir,
                project_files=[bundle, staging / BUILD_INFO_FILE],
                canGetAndSetFMUstate=True,
                canSerializeFMUstate=True,
            )
        finally:
            # the builder imports the slave module and leaves its folder on sys.path;
            # neither may leak into an importing process (e.g. one that then loads the FMU)
            sys.path[:] = saved_path
            _forget_modules(module, package)
        _add_launcher(Path(built), model=spec.model, launcher=launcher, python=python)
        os.replace(built, target)
    logger.info("built %s (source sha256 %s)", target, digest[:12])
    return target


def build_fmus(out_dir, *, force: bool = False, python: str | os.PathLike | None = None) -> dict[str, Path]:
    """Build both FMUs; skip each whose source hash matches the FMU already there.

    Parameters
    ----------
    out_dir : str or Path
        Output folder, created if missing.
    force : bool
        Rebuild even when nothing changed.
    python : str or Path, optional
        The interpreter of the FMUs' worker process (default: this one, ``sys.executable``);
        checked with `check_worker_python`.

    Returns
    -------
    dict
        ``{"PendulumPlant": Path, "RNFCController": Path}``.
    """
    interpreter = check_worker_python(python) if python is not None else os.path.abspath(sys.executable)
    return {spec.model: build_fmu(spec, Path(out_dir), force=force, python=interpreter) for spec in FMU_SPECS}

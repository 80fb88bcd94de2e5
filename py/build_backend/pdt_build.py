"""PEP 517 backend for pdt-py: maturin, plus the one thing its build needs from outside.

mujoco-rs links ``libmujoco.so`` from ``MUJOCO_DYNAMIC_LINK_DIR``. pip's isolated build
environment has the ``mujoco`` wheel (``build-system.requires``), whose library is named
``libmujoco.so.3.17.0``; this backend links it as ``libmujoco.so`` in a temporary directory and
points the variable there. The built extension finds the same library at run time through its
rpath (``$ORIGIN/../mujoco``).

Inside a pdt checkout the build reuses the checkout's ``target/`` (``CARGO_TARGET_DIR``), so a
re-install recompiles only what changed instead of burn from scratch. Both variables are left
alone when already set.
"""

import glob
import importlib.util
import os
import tempfile

import maturin

# The hooks that need nothing prepared are maturin's own.
get_requires_for_build_wheel = maturin.get_requires_for_build_wheel
get_requires_for_build_editable = maturin.get_requires_for_build_editable
get_requires_for_build_sdist = maturin.get_requires_for_build_sdist
build_sdist = maturin.build_sdist

_HERE = os.path.dirname(os.path.abspath(__file__))
_REPO = os.path.dirname(os.path.dirname(_HERE))


def _prepare():
    if not os.environ.get("MUJOCO_DYNAMIC_LINK_DIR"):
        spec = importlib.util.find_spec("mujoco")
        if spec is None or not spec.submodule_search_locations:
            raise RuntimeError("pdt-py build: the mujoco package is missing (pip installs it from build-system.requires)")
        where = list(spec.submodule_search_locations)[0]
        libs = sorted(glob.glob(os.path.join(where, "libmujoco.so.*")))
        if not libs:
            raise RuntimeError(f"pdt-py build: no libmujoco.so.* in {where}")
        link = tempfile.mkdtemp(prefix="pdt-mujoco-link-")
        os.symlink(libs[-1], os.path.join(link, "libmujoco.so"))
        os.environ["MUJOCO_DYNAMIC_LINK_DIR"] = link
    workspace = os.path.join(_REPO, "Cargo.toml")
    if not os.environ.get("CARGO_TARGET_DIR") and os.path.isfile(workspace):
        os.environ["CARGO_TARGET_DIR"] = os.path.join(_REPO, "target")


def build_wheel(wheel_directory, config_settings=None, metadata_directory=None):
    _prepare()
    return maturin.build_wheel(wheel_directory, config_settings, metadata_directory)


def build_editable(wheel_directory, config_settings=None, metadata_directory=None):
    _prepare()
    return maturin.build_editable(wheel_directory, config_settings, metadata_directory)


def prepare_metadata_for_build_wheel(metadata_directory, config_settings=None):
    _prepare()
    return maturin.prepare_metadata_for_build_wheel(metadata_directory, config_settings)


def prepare_metadata_for_build_editable(metadata_directory, config_settings=None):
    _prepare()
    return maturin.prepare_metadata_for_build_editable(metadata_directory, config_settings)

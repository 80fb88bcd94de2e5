//! Links against the MuJoCo library that `just setup` found in the `mujoco` wheel, and records
//! where it lives, so binaries run without `LD_LIBRARY_PATH` (SPEC.md §3).
//!
//! mujoco-rs links `libmujoco.so` from `MUJOCO_DYNAMIC_LINK_DIR` (a symlink there); the loader then
//! looks for the library's soname (`libmujoco.so.3.17.0`) beside the file the symlink points to.
//! Both directories go into the rpath of this crate's tests and, through `links` metadata
//! (`DEP_PDT_MUJOCO_RPATH`), of the `pdt` binary. The gymnasium robot XMLs sit in the same
//! site-packages, so their directory is baked in as the default asset path.

use std::path::{Path, PathBuf};

fn main() {
    println!("cargo::rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    let Some(dir) = std::env::var_os("MUJOCO_DYNAMIC_LINK_DIR") else {
        panic!(
            "MUJOCO_DYNAMIC_LINK_DIR is not set: run `just setup` (it makes .venv/mujoco-link), \
             or point it at a directory holding libmujoco.so from mujoco==3.17.0"
        );
    };
    let dir = PathBuf::from(dir);
    let lib = dir.join("libmujoco.so");
    println!("cargo::rerun-if-changed={}", lib.display());
    let real = std::fs::canonicalize(&lib).unwrap_or_else(|e| {
        panic!(
            "{}: {e}: run `just setup`, which links the mujoco wheel's library there",
            lib.display()
        )
    });
    let wheel_dir = real.parent().unwrap_or(Path::new("/")).to_path_buf();
    let mut rpath = vec![dir.clone()];
    if wheel_dir != dir {
        rpath.push(wheel_dir.clone());
    }
    let joined = rpath
        .iter()
        .map(|p| p.display().to_string())
        .collect::<Vec<_>>()
        .join(":");
    println!("cargo::rustc-link-arg=-Wl,-rpath,{joined}");
    println!("cargo::metadata=rpath={joined}");

    // site-packages/mujoco/libmujoco.so.X -> site-packages/gymnasium/envs/mujoco/assets
    let assets = wheel_dir
        .parent()
        .map(|site| site.join("gymnasium/envs/mujoco/assets"))
        .unwrap_or_default();
    println!("cargo::rustc-env=PDT_BUILD_ASSETS={}", assets.display());
}

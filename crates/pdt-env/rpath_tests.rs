//! The build script of crates whose tests step MuJoCo through pdt-env: puts the library's
//! directories (found by pdt-env's build script, `DEP_PDT_MUJOCO_RPATH`) into the rpath of
//! everything they link (their test binaries), so those run without `LD_LIBRARY_PATH`.
fn main() {
    if let Ok(rpath) = std::env::var("DEP_PDT_MUJOCO_RPATH") {
        println!("cargo::rustc-link-arg=-Wl,-rpath,{rpath}");
    }
}

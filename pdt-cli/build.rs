//! Puts the MuJoCo library's directories (found by pdt-env's build script) into the binary's
//! rpath, so `pdt` runs without `LD_LIBRARY_PATH`.
fn main() {
    if let Ok(rpath) = std::env::var("DEP_PDT_MUJOCO_RPATH") {
        println!("cargo::rustc-link-arg-bins=-Wl,-rpath,{rpath}");
    }
}

//! The extension finds libmujoco in the `mujoco` wheel installed beside it
//! (`site-packages/pdt/_pdt.abi3.so` -> `site-packages/mujoco/libmujoco.so.3.17.0`), so a
//! process that also imports `mujoco` loads one library (SPEC.md §3).
fn main() {
    println!("cargo::rustc-link-arg-cdylib=-Wl,-rpath,$ORIGIN/../mujoco");
}

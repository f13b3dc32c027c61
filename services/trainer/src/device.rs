//! Device choice. rustc links with `--as-needed`, which drops libtorch_cuda.so (nothing in
//! the binary references it directly), so CUDA would look absent even on a GPU machine; the
//! library is therefore loaded explicitly before the first CUDA query. On a CPU-only libtorch
//! the load fails quietly and the CPU is used.

use tch::Device;

/// Loads libtorch_cuda.so (from libtorch's directory, else the loader's search path).
fn load_cuda() {
    let dir = option_env!("QUARRY_LIBTORCH_LIB").unwrap_or("");
    for name in [format!("{dir}/libtorch_cuda.so"), "libtorch_cuda.so".to_string()] {
        let Ok(c) = std::ffi::CString::new(name) else { continue };
        // SAFETY: dlopen with a valid C string; the handle is intentionally never closed.
        let h = unsafe { libc::dlopen(c.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
        if !h.is_null() {
            return;
        }
    }
}

/// `cpu`, `cuda` (error when absent) or `auto` (CUDA when available).
pub fn choose(name: &str) -> Result<Device, String> {
    match name {
        "cpu" => Ok(Device::Cpu),
        "cuda" | "auto" => {
            load_cuda();
            if tch::Cuda::is_available() {
                Ok(Device::Cuda(0))
            } else if name == "auto" {
                Ok(Device::Cpu)
            } else {
                Err("--device cuda: no CUDA device visible to libtorch (is this a CPU-only machine or torch build?)"
                    .into())
            }
        }
        other => Err(format!("device `{other}`: use cpu, cuda or auto")),
    }
}

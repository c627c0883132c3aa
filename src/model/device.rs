//! Where the network runs: the CPU (burn's Flex backend with pushbox's own kernels, the reference
//! that reproduces bit for bit) or a GPU through burn's own ops (pushbox's kernels are CPU-only):
//! CUDA in a binary built with the `cuda` cargo feature, wgpu (Vulkan, Metal, DX12) with `wgpu`.

use std::fmt;
use std::str::FromStr;

use burn::tensor::Device;

use crate::error::{Error, Result};

/// A compute device as written on the command line: `cpu`, `cuda`, `cuda:N` or `wgpu`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ComputeDevice {
    #[default]
    Cpu,
    /// The GPU with this CUDA index.
    Cuda(usize),
    /// wgpu's default adapter: a high-power GPU first; `CUBECL_WGPU_DEFAULT_DEVICE` (for
    /// example `DiscreteGpu(1)` or `Cpu`) picks another.
    Wgpu,
}

impl ComputeDevice {
    /// The cargo feature of the backend this device needs (none for the CPU), and whether this
    /// binary was built with it.
    fn backend_feature(self) -> Option<(&'static str, bool)> {
        match self {
            ComputeDevice::Cpu => None,
            ComputeDevice::Cuda(_) => Some(("cuda", cfg!(feature = "cuda"))),
            ComputeDevice::Wgpu => Some(("wgpu", cfg!(feature = "wgpu"))),
        }
    }

    /// Whether this binary was built with the backend the device needs.
    pub fn built(self) -> bool {
        self.backend_feature().is_none_or(|(_, built)| built)
    }

    /// The burn device; a GPU device in a binary built without its backend is an error that
    /// says how to build one.
    pub fn burn(self) -> Result<Device> {
        if let Some((feature, false)) = self.backend_feature() {
            return Err(Error::Invalid(format!(
                "device {self}: this pushbox binary was built without that backend; build it with \
                 `cargo build --release --features {feature}` (see the README's GPU section)"
            )));
        }
        match self {
            ComputeDevice::Cpu => Ok(Device::flex()),
            #[cfg(feature = "cuda")]
            ComputeDevice::Cuda(index) => {
                check_cuda_device(index)?;
                Ok(Device::cuda(index))
            }
            #[cfg(feature = "wgpu")]
            ComputeDevice::Wgpu => Ok(Device::wgpu(burn::tensor::DeviceKind::DefaultDevice)),
            #[allow(unreachable_patterns)]
            _ => unreachable!("a device whose backend is not built was refused above"),
        }
    }

    /// Whether pushbox's own CPU kernels can run here (they need burn's Flex backend).
    pub fn runs_fast_kernels(self) -> bool {
        self == ComputeDevice::Cpu
    }
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            ComputeDevice::Cpu => f.write_str("cpu"),
            ComputeDevice::Cuda(index) => write!(f, "cuda:{index}"),
            ComputeDevice::Wgpu => f.write_str("wgpu"),
        }
    }
}

impl serde::Serialize for ComputeDevice {
    fn serialize<S: serde::Serializer>(&self, serializer: S) -> std::result::Result<S::Ok, S::Error> {
        serializer.collect_str(self)
    }
}

impl FromStr for ComputeDevice {
    type Err = Error;

    fn from_str(text: &str) -> Result<Self> {
        let invalid = || Error::Invalid(format!("device {text:?}: expected cpu, cuda, cuda:N (N a GPU index) or wgpu"));
        match text {
            "cpu" => Ok(ComputeDevice::Cpu),
            "wgpu" => Ok(ComputeDevice::Wgpu),
            "cuda" => Ok(ComputeDevice::Cuda(0)),
            _ => text
                .strip_prefix("cuda:")
                .and_then(|index| index.parse().ok())
                .map(ComputeDevice::Cuda)
                .ok_or_else(invalid),
        }
    }
}

/// Asks the NVIDIA driver, before burn's CUDA runtime does, whether GPU `index` exists. The
/// runtime loads the driver on a device thread and panics there when the library is missing, so
/// a machine without a GPU would otherwise end in a panic instead of an error: the driver is
/// loaded here as the runtime would load it, and `cuInit` and `cuDeviceGetCount` answer.
#[cfg(all(feature = "cuda", target_os = "linux"))]
fn check_cuda_device(index: usize) -> Result<()> {
    use std::ffi::{c_int, c_uint, CStr};
    let refuse = |why: String| Err(Error::Invalid(format!("device cuda:{index}: {why}")));
    let names: [&CStr; 2] = [c"libcuda.so.1", c"libcuda.so"];
    // SAFETY: dlopen with a valid C string; the handle is never closed (the runtime loads the same
    // library again and shares it).
    let Some(driver) = names
        .iter()
        .map(|name| unsafe { libc::dlopen(name.as_ptr(), libc::RTLD_NOW | libc::RTLD_LOCAL) })
        .find(|handle| !handle.is_null())
    else {
        return refuse(
            "the NVIDIA driver library (libcuda.so.1) is not installed here or not on the loader's path \
             (LD_LIBRARY_PATH): this machine has no usable GPU; use --device cpu"
                .into(),
        );
    };
    // SAFETY: dlsym on a live handle with valid C strings.
    let (init, count) = unsafe { (libc::dlsym(driver, c"cuInit".as_ptr()), libc::dlsym(driver, c"cuDeviceGetCount".as_ptr())) };
    if init.is_null() || count.is_null() {
        return refuse("the NVIDIA driver library found lacks cuInit or cuDeviceGetCount".into());
    }
    // SAFETY: the driver API's signatures: CUresult cuInit(unsigned int) and
    // CUresult cuDeviceGetCount(int *).
    let init: unsafe extern "C" fn(c_uint) -> c_int = unsafe { std::mem::transmute(init) };
    let count: unsafe extern "C" fn(*mut c_int) -> c_int = unsafe { std::mem::transmute(count) };
    let status = unsafe { init(0) };
    if status != 0 {
        return refuse(format!("the NVIDIA driver did not start (cuInit returned CUDA error {status}; 100 means no GPU)"));
    }
    let mut devices: c_int = 0;
    let status = unsafe { count(&mut devices) };
    if status != 0 {
        return refuse(format!("the NVIDIA driver could not count its GPUs (CUDA error {status})"));
    }
    if index >= devices.max(0) as usize {
        return refuse(format!("the driver sees {devices} GPU(s); expected an index below that"));
    }
    Ok(())
}

#[cfg(all(feature = "cuda", not(target_os = "linux")))]
fn check_cuda_device(_index: usize) -> Result<()> {
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_print_and_round_trip() {
        for (text, device) in [
            ("cpu", ComputeDevice::Cpu),
            ("cuda:0", ComputeDevice::Cuda(0)),
            ("cuda:3", ComputeDevice::Cuda(3)),
            ("wgpu", ComputeDevice::Wgpu),
        ] {
            assert_eq!(text.parse::<ComputeDevice>().unwrap(), device);
            assert_eq!(device.to_string(), text);
        }
        assert_eq!("cuda".parse::<ComputeDevice>().unwrap(), ComputeDevice::Cuda(0));
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", "wgpu:0", ""] {
            let message = bad.parse::<ComputeDevice>().unwrap_err().to_string();
            assert!(message.contains("expected cpu, cuda, cuda:N (N a GPU index) or wgpu"), "{bad}: {message}");
        }
    }

    #[test]
    fn the_cpu_is_flex_and_a_gpu_needs_the_cuda_build() {
        assert_eq!(ComputeDevice::Cpu.burn().unwrap(), Device::flex());
        assert!(ComputeDevice::Cpu.runs_fast_kernels());
        assert!(!ComputeDevice::Cuda(0).runs_fast_kernels());
        assert!(!ComputeDevice::Wgpu.runs_fast_kernels());
        for (device, feature) in [(ComputeDevice::Cuda(1), "cuda"), (ComputeDevice::Wgpu, "wgpu")] {
            if !device.built() {
                let message = device.burn().unwrap_err().to_string();
                assert!(message.contains(&device.to_string()) && message.contains(&format!("--features {feature}")), "{message}");
            }
        }
    }
}

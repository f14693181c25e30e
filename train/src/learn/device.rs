//! `--device flex|vulkan|cuda` (TRAINING.md, Backends). flex is the default and the CI
//! backend. vulkan exists in binaries built with the `vulkan` feature; before burn gets a
//! Vulkan device the machine's Vulkan adapters are listed, because without one cubecl-wgpu
//! panics inside its runtime thread ("Unable to acquire wgpu device: AdapterUnavailable")
//! instead of returning an error. cuda exists with the `cuda` feature (whose build needs
//! LLVM 23: scripts/cuda_toolchain.sh); before burn gets a CUDA device the driver library is
//! loaded and its devices counted, because without a driver burn's device thread panics
//! ("Unable to dynamically load the \"cuda\" shared library").

use burn::tensor::Device;

/// The backends a `--device` may name.
pub const NAMES: [&str; 3] = ["flex", "vulkan", "cuda"];

/// The device `name` names, or an error saying why this binary or machine has none.
pub fn open(name: &str) -> Result<Device, String> {
    match name {
        "flex" => Ok(Device::flex()),
        #[cfg(feature = "vulkan")]
        "vulkan" => vulkan::open(),
        #[cfg(feature = "cuda")]
        "cuda" => cuda::open(),
        #[cfg(not(feature = "vulkan"))]
        "vulkan" => Err(unbuilt(name)),
        #[cfg(not(feature = "cuda"))]
        "cuda" => Err(unbuilt(name)),
        other => Err(format!("--device {other:?}: expected one of {}", NAMES.join(", "))),
    }
}

#[cfg(not(all(feature = "vulkan", feature = "cuda")))]
fn unbuilt(name: &str) -> String {
    format!(
        "--device {name}: this binary was built without the `{name}` feature (cargo build --release --features {name})"
    )
}

#[cfg(feature = "cuda")]
mod cuda {
    use burn::tensor::Device;
    use cudarc::driver::{result, sys};

    pub fn open() -> Result<Device, String> {
        // SAFETY: only tries to load libcuda (no symbol is called)
        if !unsafe { sys::is_culib_present() } {
            return Err("--device cuda: this machine has no CUDA driver (libcuda.so could not be loaded). \
                        Use --device flex"
                .into());
        }
        result::init()
            .map_err(|e| format!("--device cuda: the CUDA driver did not start: {e:?}. Use --device flex"))?;
        let count = result::device::get_count().map_err(|e| format!("--device cuda: counting CUDA devices: {e:?}"))?;
        if count < 1 {
            return Err("--device cuda: the CUDA driver sees no GPU. Use --device flex".into());
        }
        eprintln!("device: cuda, device 0 of {count}");
        Ok(Device::cuda(0))
    }
}

#[cfg(feature = "vulkan")]
mod vulkan {
    use burn::tensor::{Device, DeviceKind};
    use std::future::Future;
    use std::pin::pin;
    use std::task::{Context, Poll, Waker};

    /// Drives a future on this thread (wgpu's native adapter listing is ready at once).
    fn block_on<F: Future>(future: F) -> F::Output {
        let mut future = pin!(future);
        let mut context = Context::from_waker(Waker::noop());
        loop {
            if let Poll::Ready(value) = future.as_mut().poll(&mut context) {
                return value;
            }
            std::thread::yield_now();
        }
    }

    /// The Vulkan adapters of this machine.
    pub fn adapters() -> Vec<wgpu::AdapterInfo> {
        let instance = wgpu::Instance::new(wgpu::InstanceDescriptor {
            backends: wgpu::Backends::VULKAN,
            ..wgpu::InstanceDescriptor::new_without_display_handle()
        });
        block_on(instance.enumerate_adapters(wgpu::Backends::VULKAN)).iter().map(wgpu::Adapter::get_info).collect()
    }

    pub fn open() -> Result<Device, String> {
        let found = adapters();
        let describe =
            |a: &wgpu::AdapterInfo| format!("{} ({:?}, driver {} {})", a.name, a.device_type, a.driver, a.driver_info);
        // the first GPU: index 0 of its kind in burn's DeviceKind
        let first = found.iter().find_map(|a| {
            let kind = match a.device_type {
                wgpu::DeviceType::DiscreteGpu => DeviceKind::DiscreteGpu(0),
                wgpu::DeviceType::IntegratedGpu => DeviceKind::IntegratedGpu(0),
                wgpu::DeviceType::VirtualGpu => DeviceKind::VirtualGpu(0),
                _ => return None,
            };
            Some((a, kind))
        });
        if let Some((a, kind)) = first {
            eprintln!("device: vulkan on {}", describe(a));
            return Ok(Device::vulkan(kind));
        }
        let listed = if found.is_empty() {
            "none (is libvulkan.so.1 and a GPU driver's ICD installed?)".to_string()
        } else {
            found.iter().map(describe).collect::<Vec<_>>().join("; ")
        };
        Err(format!("--device vulkan: this machine has no Vulkan GPU; adapters found: {listed}. Use --device flex"))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_and_unbuilt_backends_are_errors() {
        assert!(open("flex").is_ok());
        let e = open("tpu").unwrap_err();
        assert!(e.contains("\"tpu\"") && e.contains("flex, vulkan, cuda"), "{e}");
        #[cfg(not(feature = "cuda"))]
        assert!(open("cuda").unwrap_err().contains("--features cuda"));
        #[cfg(not(feature = "vulkan"))]
        assert!(open("vulkan").unwrap_err().contains("--features vulkan"));
    }

    /// In a cuda build: a machine without a CUDA driver or GPU gets a plain error, not
    /// burn's panic; one with a GPU gets a device that computes.
    #[cfg(feature = "cuda")]
    #[test]
    fn cuda_opens_or_says_why_not() {
        match open("cuda") {
            Ok(device) => {
                let x = burn::tensor::Tensor::<1>::from_data([1.0f32, 2.0, 3.0], &device);
                let sum = crate::learn::reduce::sum(x).into_data().try_to_vec::<f32>().unwrap()[0];
                assert_eq!(sum, 6.0);
            }
            Err(e) => assert!(e.starts_with("--device cuda:") && e.contains("--device flex"), "{e}"),
        }
    }

    /// In a vulkan build: a machine without a Vulkan GPU gets a plain error, not burn's
    /// panic; one with a GPU gets a device that computes.
    #[cfg(feature = "vulkan")]
    #[test]
    fn vulkan_opens_or_says_why_not() {
        match open("vulkan") {
            Ok(device) => {
                let x = burn::tensor::Tensor::<1>::from_data([1.0f32, 2.0, 3.0], &device);
                let sum = crate::learn::reduce::sum(x).into_data().try_to_vec::<f32>().unwrap()[0];
                assert_eq!(sum, 6.0);
            }
            Err(e) => assert!(e.contains("no Vulkan GPU") && e.contains("--device flex"), "{e}"),
        }
    }
}

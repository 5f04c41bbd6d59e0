//! Which device the models compute on: the one place that says it.
//!
//! A run computes on one device, chosen once per process before any model is built
//! ([`ComputeDevice::select`], from the `disco` command's `--device`), and every place that
//! builds or loads a model for the run asks [`compute_device`] for it. The choice is
//! process-wide rather than passed down on purpose: it is a property of the run, like rayon's
//! thread pool, never differs between two models of one run (a policy and the student trained
//! from it must share a device), and passing it explicitly would add a parameter to every
//! constructor between the command line and the models (policy loading, training, resumption,
//! the dynamics model, the samplers, the pipeline's stages) and to every test calling them, for
//! a value that is always the same. Nothing selects it in tests, so they compute on the CPU
//! (Flex) device as before; a second, different selection is an error rather than a silent
//! switch, since models built before it would stay on the old device.
//!
//! The CPU device is burn's Flex backend, where the crate's fused CPU kernels run;
//! a CUDA device (the `cuda` cargo feature) takes the burn-op composition of the same layers.

use std::fmt;
use std::str::FromStr;
use std::sync::OnceLock;

use burn::tensor::Device;

/// Where the models compute: the CPU (burn's Flex backend) or a CUDA GPU by index.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum ComputeDevice {
    /// burn's Flex CPU backend (the default, the tested one).
    #[default]
    Cpu,
    /// CUDA device `N` (`cuda` is `cuda:0`); needs a build with the `cuda` feature.
    Cuda(usize),
}

/// Why a device could not be parsed or selected. Each message is one line naming the value.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum DeviceError {
    /// The text is not `cpu`, `cuda` or `cuda:N`.
    #[error("unknown device `{0}`: expected `cpu`, `cuda` or `cuda:N` (N a GPU index)")]
    Unknown(String),
    /// A CUDA device was asked of a build without the `cuda` feature.
    #[error(
        "device `{0}`: this disco was built without the `cuda` feature: rebuild with \
         `cargo build --release --features cuda`"
    )]
    NoCudaFeature(ComputeDevice),
    /// The CUDA build found fewer GPUs than the index needs (none where no NVIDIA driver is
    /// installed).
    #[error("device `{requested}`: the NVIDIA driver sees {found} CUDA device(s) on this machine")]
    NoSuchGpu {
        /// What was asked for.
        requested: ComputeDevice,
        /// CUDA devices the driver reports.
        found: usize,
    },
    /// The process chose another device already.
    #[error("the compute device is `{current}` already; `{requested}` cannot replace it")]
    AlreadySelected {
        /// The device chosen first.
        current: ComputeDevice,
        /// The later, different choice.
        requested: ComputeDevice,
    },
}

impl fmt::Display for ComputeDevice {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Self::Cpu => f.write_str("cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl FromStr for ComputeDevice {
    type Err = DeviceError;

    /// `cpu`, `cuda` (GPU 0) or `cuda:N`, case-insensitive, surrounding blanks ignored.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let unknown = || DeviceError::Unknown(s.to_string());
        let lower = s.trim().to_ascii_lowercase();
        match lower.as_str() {
            "cpu" => Ok(Self::Cpu),
            "cuda" => Ok(Self::Cuda(0)),
            other => {
                let index = other.strip_prefix("cuda:").ok_or_else(unknown)?;
                // `usize::from_str` takes a leading `+`; an index is digits only.
                if index.is_empty() || !index.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(unknown());
                }
                index.parse().map(Self::Cuda).map_err(|_| unknown())
            }
        }
    }
}

/// The device chosen by [`ComputeDevice::select`], with the burn device it resolved to.
static SELECTED: OnceLock<(ComputeDevice, Device)> = OnceLock::new();

impl ComputeDevice {
    /// The burn device (without autodiff: training adds `.autodiff()`), checking that this
    /// build and machine have it: a CUDA device needs the `cuda` feature and a GPU of that
    /// index.
    pub fn device(self) -> Result<Device, DeviceError> {
        match self {
            Self::Cpu => Ok(Device::flex()),
            Self::Cuda(index) => cuda(self, index),
        }
    }

    /// Makes this the device of every model the process builds from now on
    /// ([`compute_device`]). Selecting the same device again is a no-op; another one fails,
    /// as does a device this build or machine lacks.
    pub fn select(self) -> Result<(), DeviceError> {
        let device = self.device()?;
        let (current, _) = SELECTED.get_or_init(|| (self, device));
        if *current == self {
            Ok(())
        } else {
            Err(DeviceError::AlreadySelected {
                current: *current,
                requested: self,
            })
        }
    }

    /// The device selected for this process, [`ComputeDevice::Cpu`] when none was.
    pub fn selected() -> Self {
        SELECTED.get().map_or(Self::Cpu, |(d, _)| *d)
    }
}

/// The device models compute on: the one [`ComputeDevice::select`]ed, else the CPU (Flex).
/// Without autodiff; training adds `.autodiff()`.
pub fn compute_device() -> Device {
    SELECTED
        .get()
        .map_or_else(Device::flex, |(_, device)| device.clone())
}

/// The selected device as a timing should name it: `cpu (Flex)`, or `cuda:N (<the GPU's
/// name>)`.
pub fn compute_device_name() -> String {
    match ComputeDevice::selected() {
        ComputeDevice::Cpu => "cpu (Flex)".to_string(),
        gpu @ ComputeDevice::Cuda(_) => format!("{gpu} ({})", gpu_name(&compute_device())),
    }
}

#[cfg(feature = "cuda")]
fn gpu_name(device: &Device) -> String {
    device
        .identity()
        .map_or_else(|| "unnamed GPU".to_string(), |identity| identity.name)
}

// Unreachable: a CUDA device is selected only in a `cuda` build.
#[cfg(not(feature = "cuda"))]
fn gpu_name(_device: &Device) -> String {
    "no CUDA support".to_string()
}

#[cfg(feature = "cuda")]
fn cuda(requested: ComputeDevice, index: usize) -> Result<Device, DeviceError> {
    use burn::tensor::DeviceType;
    // Counting is safe without a driver: cubecl checks for libcuda before loading it and
    // reports no devices, where opening a device would panic.
    let found = Device::enumerate(DeviceType::Cuda).len();
    if index >= found {
        return Err(DeviceError::NoSuchGpu { requested, found });
    }
    Ok(Device::cuda(index))
}

#[cfg(not(feature = "cuda"))]
fn cuda(requested: ComputeDevice, _index: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NoCudaFeature(requested))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_cpu_cuda_and_cuda_index() {
        assert_eq!("cpu".parse(), Ok(ComputeDevice::Cpu));
        assert_eq!(" CPU ".parse(), Ok(ComputeDevice::Cpu));
        assert_eq!("cuda".parse(), Ok(ComputeDevice::Cuda(0)));
        assert_eq!("cuda:0".parse(), Ok(ComputeDevice::Cuda(0)));
        assert_eq!("cuda:1".parse(), Ok(ComputeDevice::Cuda(1)));
        assert_eq!("CUDA:12".parse(), Ok(ComputeDevice::Cuda(12)));
        for d in [ComputeDevice::Cpu, ComputeDevice::Cuda(3)] {
            assert_eq!(d.to_string().parse(), Ok(d), "{d} round-trips");
        }
    }

    #[test]
    fn rejects_other_values_naming_them() {
        for bad in [
            "", "gpu", "cuda:", "cuda:x", "cuda:-1", "cuda:+1", "cuda:1:2", "cuda1", "cpu:0",
            "metal",
        ] {
            let err = bad.parse::<ComputeDevice>().unwrap_err();
            assert_eq!(err, DeviceError::Unknown(bad.to_string()));
            let message = err.to_string();
            assert!(message.contains(&format!("`{bad}`")), "{message}");
            assert!(!message.contains('\n'), "one line: {message}");
        }
    }

    #[test]
    fn cpu_is_flex_and_the_default() {
        assert_eq!(ComputeDevice::default(), ComputeDevice::Cpu);
        assert_eq!(ComputeDevice::Cpu.device(), Ok(Device::flex()));
    }

    /// Nothing in the tests selects a device (a selection would hold for the whole test
    /// binary), so models built in tests compute on Flex.
    #[test]
    fn unselected_process_computes_on_flex() {
        assert_eq!(ComputeDevice::selected(), ComputeDevice::Cpu);
        assert_eq!(compute_device(), Device::flex());
        assert_eq!(compute_device_name(), "cpu (Flex)");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_rebuild() {
        for d in [ComputeDevice::Cuda(0), ComputeDevice::Cuda(1)] {
            let err = d.device().unwrap_err();
            assert_eq!(err, DeviceError::NoCudaFeature(d));
            assert_eq!(d.select(), Err(DeviceError::NoCudaFeature(d)));
            let message = err.to_string();
            assert!(message.contains(&format!("device `{d}`")), "{message}");
            assert!(
                message.contains("built without the `cuda` feature")
                    && message.contains("cargo build --release --features cuda"),
                "{message}"
            );
            assert!(!message.contains('\n'), "one line: {message}");
        }
        // A failed selection selects nothing.
        assert_eq!(ComputeDevice::selected(), ComputeDevice::Cpu);
    }
}

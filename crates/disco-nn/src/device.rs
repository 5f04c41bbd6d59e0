//! Which device the models compute on, as a value.
//!
//! A job says where it runs ([`ComputeDevice`]: `cpu`, `cuda`, `cuda:N`, in its spec and on
//! the command line's `--device`), resolves it once ([`ComputeDevice::device`]) and hands the
//! burn [`Device`] to everything it builds or loads: there is no process-wide choice, so two
//! jobs of one program (a notebook, a policy server) may compute on different devices, and a
//! model is always on the device its caller gave it. [`cpu_device`] is the default.
//!
//! The CPU device is burn's Flex backend, where the crate's fused CPU kernels run;
//! a CUDA device (the `cuda` cargo feature) takes the burn-op composition of the same layers.

use std::fmt;
use std::str::FromStr;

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

impl ComputeDevice {
    /// The burn device (without autodiff: training adds `.autodiff()`), checking that this
    /// build and machine have it: a CUDA device needs the `cuda` feature and a GPU of that
    /// index.
    pub fn device(self) -> Result<Device, DeviceError> {
        match self {
            Self::Cpu => Ok(cpu_device()),
            Self::Cuda(index) => cuda(self, index),
        }
    }

    /// This device as a timing should name it: `cpu (Flex)`, or `cuda:N (<the GPU's name>)`
    /// for `device`, what it resolved to.
    pub fn label(self, device: &Device) -> String {
        match self {
            Self::Cpu => "cpu (Flex)".to_string(),
            gpu @ Self::Cuda(_) => format!("{gpu} ({})", gpu_name(device)),
        }
    }
}

/// The CPU device (burn's Flex backend): where every job computes unless it says otherwise.
pub fn cpu_device() -> Device {
    Device::flex()
}

/// Written as its name (`cpu`, `cuda:1`), as the command line and configs spell it.
impl serde::Serialize for ComputeDevice {
    fn serialize<S: serde::Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> serde::Deserialize<'de> for ComputeDevice {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let name = String::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
}

#[cfg(feature = "cuda")]
fn gpu_name(device: &Device) -> String {
    device
        .identity()
        .map_or_else(|| "unnamed GPU".to_string(), |identity| identity.name)
}

// Unreachable: a CUDA device resolves only in a `cuda` build.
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

    #[test]
    fn names_itself_in_timings_and_in_files() {
        assert_eq!(ComputeDevice::Cpu.label(&cpu_device()), "cpu (Flex)");
        let json = serde_json::to_string(&ComputeDevice::Cuda(2)).unwrap();
        assert_eq!(json, "\"cuda:2\"");
        assert_eq!(
            serde_json::from_str::<ComputeDevice>(&json).unwrap(),
            ComputeDevice::Cuda(2)
        );
        let err = serde_json::from_str::<ComputeDevice>("\"gpu\"").unwrap_err();
        assert!(err.to_string().contains("unknown device `gpu`"), "{err}");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_rebuild() {
        for d in [ComputeDevice::Cuda(0), ComputeDevice::Cuda(1)] {
            let err = d.device().unwrap_err();
            assert_eq!(err, DeviceError::NoCudaFeature(d));
            let message = err.to_string();
            assert!(message.contains(&format!("device `{d}`")), "{message}");
            assert!(
                message.contains("built without the `cuda` feature")
                    && message.contains("cargo build --release --features cuda"),
                "{message}"
            );
            assert!(!message.contains('\n'), "one line: {message}");
        }
    }
}

//! Where the plans are computed, chosen by name at run time.
//!
//! A server asked for `wgpu` must still answer where no adapter is found
//! (a replica scheduled on a machine without a GPU, a driver that failed
//! to load): it runs on the fused CPU kernel and says so, in `/readyz`
//! and in its log, rather than refusing to start. Only an engine this
//! build does not know at all is an error, since no machine would help.
//!
//! burn brings a wgpu device up lazily and panics, at the first kernel,
//! when it cannot; so the adapter is acquired here, once a process, with
//! cubecl's fallible setup, and the answer (the adapter or why none) is
//! kept. A software Vulkan device (Mesa's lavapipe) is an adapter like
//! any other: that is how CI runs this path without a GPU.

use burn::tensor::{DType, Device};

use crate::error::{Error, Result};

/// Where the plans are computed.
#[derive(Debug, Clone)]
pub enum Engine {
    /// The fused kernel on this machine's threads, in f32.
    Cpu,
    /// burn tensors on a device, in a dtype (f32 or f64).
    Tensor(Device, DType),
}

/// The CPU device (burn's flex backend).
pub fn cpu_device() -> Device {
    Device::flex()
}

/// The engine a server runs on: what it was asked for, and, when that
/// could not be had, why it runs on the CPU instead.
#[derive(Debug, Clone)]
pub struct EngineChoice {
    pub engine: Engine,
    /// The name asked for (`cpu`, `wgpu`, …).
    pub asked: String,
    /// What runs: `cpu (fused kernel)`, or the device and its adapter.
    pub runs: String,
    /// Why `asked` is not what runs; `None` when it is.
    pub fallback: Option<String>,
}

impl Engine {
    /// By name: `cpu` (the fused kernel), `flex` (burn's CPU backend, f32),
    /// `flex-f64`, and `wgpu` (or `gpu`) where the feature is built, which
    /// fails when no adapter is found (see [`Engine::choose`]).
    pub fn named(name: &str) -> Result<Engine> {
        match name {
            "cpu" => Ok(Engine::Cpu),
            "flex" => Ok(Engine::Tensor(cpu_device(), DType::F32)),
            "flex-f64" => Ok(Engine::Tensor(cpu_device(), DType::F64)),
            #[cfg(feature = "wgpu")]
            "wgpu" | "gpu" => wgpu_adapter()
                .map(|_| Engine::Tensor(Device::wgpu(Default::default()), DType::F32))
                .map_err(|why| Error::Unavailable(format!("engine wgpu: {why}"))),
            other => Err(Error::InvalidArgument(format!(
                "engine {other:?}: this build knows cpu, flex, flex-f64{}",
                if cfg!(feature = "wgpu") {
                    ", wgpu"
                } else {
                    " (build with --features wgpu for a GPU)"
                }
            ))),
        }
    }

    /// As [`Engine::named`], but a device that is not there falls back to
    /// the fused CPU kernel, with the reason kept; a name this build does
    /// not know is still an error.
    pub fn choose(name: &str) -> Result<EngineChoice> {
        let asked = name.to_string();
        match Engine::named(name) {
            Ok(engine) => {
                let runs = engine.describe();
                Ok(EngineChoice {
                    engine,
                    asked,
                    runs,
                    fallback: None,
                })
            }
            Err(Error::Unavailable(why)) => Ok(EngineChoice {
                engine: Engine::Cpu,
                asked,
                runs: Engine::Cpu.describe(),
                fallback: Some(why),
            }),
            Err(e) => Err(e),
        }
    }

    /// What runs, in words: the CPU kernel, or the device with its adapter.
    pub fn describe(&self) -> String {
        match self {
            Engine::Cpu => "cpu (fused kernel)".to_string(),
            Engine::Tensor(device, dtype) if is_cpu(device) => format!("flex ({dtype:?})"),
            Engine::Tensor(_, dtype) => match wgpu_adapter() {
                Ok(adapter) => format!("wgpu ({dtype:?}) on {adapter}"),
                Err(_) => format!("wgpu ({dtype:?})"),
            },
        }
    }

    /// A short name, for metrics and a solver key: `cpu`, `flex`, `wgpu`.
    pub fn name(&self) -> &'static str {
        match self {
            Engine::Cpu => "cpu",
            Engine::Tensor(device, _) if is_cpu(device) => "flex",
            Engine::Tensor(..) => "wgpu",
        }
    }
}

fn is_cpu(device: &Device) -> bool {
    *device == cpu_device()
}

/// The wgpu adapter this process computes on, acquired at the first call
/// (name, driver, graphics API and kind), or why there is none.
#[cfg(feature = "wgpu")]
pub fn wgpu_adapter() -> std::result::Result<String, String> {
    use burn::backend::wgpu::graphics::AutoGraphicsApi;
    use burn::backend::wgpu::{RuntimeOptions, WgpuDevice, try_init_setup};
    static ADAPTER: std::sync::OnceLock<std::result::Result<String, String>> =
        std::sync::OnceLock::new();
    ADAPTER
        .get_or_init(|| {
            // registers the default device with this setup, so that
            // `Device::wgpu(WgpuDevice::default())` computes on it
            let setup = try_init_setup::<AutoGraphicsApi>(
                &WgpuDevice::default(),
                RuntimeOptions::default(),
            )
            .map_err(|e| format!("no adapter: {e}"))?;
            let info = setup.adapter.get_info();
            let driver = [info.driver.as_str(), info.driver_info.as_str()]
                .into_iter()
                .filter(|s| !s.is_empty())
                .collect::<Vec<_>>()
                .join(" ");
            let adapter = format!(
                "{} ({driver}; {:?}, {:?})",
                info.name, info.backend, info.device_type
            );
            tracing::info!(%adapter, "wgpu adapter acquired");
            Ok(adapter)
        })
        .clone()
}

/// Without the feature there is never an adapter.
#[cfg(not(feature = "wgpu"))]
pub fn wgpu_adapter() -> std::result::Result<String, String> {
    Err("this build has no wgpu feature".to_string())
}

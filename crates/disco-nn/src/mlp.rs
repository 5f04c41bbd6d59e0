//! A multilayer perceptron: `Linear → Mish → … → Linear`, the small network behind the
//! progress model (and anything else that maps one vector to another).

use burn::module::Module;
use burn::nn::Linear;
use burn::tensor::{Device, Tensor};
use serde::{Deserialize, Serialize};

use crate::keys::{join_key, keyed_tensors, load_keyed, KeyMapper, KeyNaming, KeyedModule};
use crate::mish::mish;
use crate::seeded_init::SeededInit;
use crate::{TensorMap, WeightsError};

/// Widths of an [`Mlp`]: `input → hidden[0] → … → output`, Mish between layers, none after
/// the last (the caller applies its own output function).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct MlpConfig {
    pub input: usize,
    pub hidden: Vec<usize>,
    pub output: usize,
}

impl MlpConfig {
    pub fn new(input: usize, hidden: Vec<usize>, output: usize) -> Self {
        Self {
            input,
            hidden,
            output,
        }
    }

    /// Fails, naming the width, when one is zero.
    pub fn validate(&self) -> Result<(), String> {
        if self.input == 0 || self.output == 0 || self.hidden.contains(&0) {
            return Err(format!(
                "an MLP's widths must be positive: {} → {:?} → {}",
                self.input, self.hidden, self.output
            ));
        }
        Ok(())
    }

    /// Every layer's (in, out), first to last.
    fn layers(&self) -> Vec<(usize, usize)> {
        let mut widths = vec![self.input];
        widths.extend(&self.hidden);
        widths.push(self.output);
        widths.windows(2).map(|w| (w[0], w[1])).collect()
    }

    /// A network with PyTorch's default `nn.Linear` initialisation, drawn from `seed` alone.
    pub fn init(&self, device: &Device, seed: u64) -> Mlp {
        let mut init = SeededInit::new(seed, device);
        Mlp {
            layers: self
                .layers()
                .into_iter()
                .map(|(i, o)| init.linear(i, o))
                .collect(),
        }
    }
}

/// See [`MlpConfig`]. Keys: `{2i}.weight`, `{2i}.bias` — the indices of the layers in
/// PyTorch's `nn.Sequential(Linear, Mish, Linear, …)`.
#[derive(Module, Debug)]
pub struct Mlp {
    layers: Vec<Linear>,
}

impl Mlp {
    /// `x`: `[B, input]` → `[B, output]`.
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        let last = self.layers.len() - 1;
        self.layers.iter().enumerate().fold(x, |x, (i, layer)| {
            let y = layer.forward(x);
            if i < last {
                mish(y)
            } else {
                y
            }
        })
    }

    /// A network of `config` with the weights under `prefix` in `tensors`.
    pub fn from_tensors(
        config: &MlpConfig,
        tensors: &TensorMap,
        prefix: &str,
        device: &Device,
    ) -> Result<Self, WeightsError> {
        // Parameters are lazy, so the random initialisation is never drawn.
        load_keyed(config.init(device, 0), tensors, prefix, KeyNaming::Original)
    }

    /// The weights on the host, under `prefix` + their keys (PyTorch layout).
    pub fn to_tensors(&self, prefix: &str) -> TensorMap {
        keyed_tensors(self, prefix)
    }
}

impl KeyedModule for Mlp {
    fn map_keys<M: KeyMapper>(mut self, prefix: &str, mapper: &mut M) -> Self {
        self.layers = self
            .layers
            .into_iter()
            .enumerate()
            .map(|(i, layer)| layer.map_keys(&join_key(prefix, &(2 * i).to_string()), mapper))
            .collect();
        self
    }
}

#[cfg(test)]
mod tests {
    use burn::tensor::TensorData;

    use super::*;
    use crate::cpu_device;

    fn input(device: &Device) -> Tensor<2> {
        let x: Vec<f32> = (0..12).map(|i| (i as f32 * 0.37).sin()).collect();
        Tensor::from_data(TensorData::new(x, [3, 4]), device)
    }

    #[test]
    fn weights_round_trip_under_sequential_keys() {
        let device = cpu_device();
        let config = MlpConfig::new(4, vec![8, 6], 2);
        let net = config.init(&device, 7);
        let tensors = net.to_tensors("net.");
        let mut keys: Vec<_> = tensors.keys().map(String::from).collect();
        keys.sort();
        assert_eq!(
            keys,
            [
                "net.0.bias",
                "net.0.weight",
                "net.2.bias",
                "net.2.weight",
                "net.4.bias",
                "net.4.weight"
            ]
        );
        // PyTorch layout: `[out, in]`.
        assert_eq!(tensors.get("net.2.weight").unwrap().shape, vec![6, 8]);
        let loaded = Mlp::from_tensors(&config, &tensors, "net.", &device).unwrap();
        let (a, b) = (net.forward(input(&device)), loaded.forward(input(&device)));
        assert_eq!(a.dims(), [3, 2]);
        assert_eq!(a.into_data(), b.into_data());
    }

    #[test]
    fn the_seed_alone_sets_the_initial_weights() {
        let device = cpu_device();
        let config = MlpConfig::new(4, vec![5], 3);
        let out = |seed| {
            config
                .init(&device, seed)
                .forward(input(&device))
                .into_data()
        };
        assert_eq!(out(1), out(1));
        assert_ne!(out(1), out(2));
        assert!(MlpConfig::new(4, vec![0], 3).validate().is_err());
    }
}

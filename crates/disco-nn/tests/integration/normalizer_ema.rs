//! LinearNormalizer ("limits") and EMA semantics.

use crate::common;

use burn::module::Module;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::Device;
use common::*;
use disco_nn::{EmaConfig, LinearNormalizer};

#[test]
fn limits_mode_maps_to_unit_range_and_constant_dims_to_zero() {
    // dim 0 in [-2, 6], dim 1 constant 3, dim 2 nearly constant (range 5e-5 < 1e-4).
    let data = [-2.0, 3.0, 1.0, 6.0, 3.0, 1.00005, 2.0, 3.0, 1.0];
    let norm = LinearNormalizer::fit_limits(&data, 3);
    assert_eq!(norm.scale, vec![0.25, 1.0, 1.0]);
    assert_eq!(norm.offset, vec![-0.5, -3.0, -1.0]);
    let mut rows = data.to_vec();
    norm.normalize_in_place(&mut rows);
    assert_eq!(&rows[0..2], &[-1.0, 0.0]);
    assert_eq!(&rows[3..5], &[1.0, 0.0]);
    assert_eq!(rows[2], 0.0);
    assert!(rows[5].abs() < 1e-4);
    assert_eq!(norm.input_stats.min, vec![-2.0, 3.0, 1.0]);
    assert_eq!(norm.input_stats.max, vec![6.0, 3.0, 1.00005]);
    assert!((norm.input_stats.mean[0] - 2.0).abs() < 1e-6);
    assert!((norm.input_stats.std[0] - 4.0).abs() < 1e-6); // unbiased: sqrt((16+16+0)/2)
    norm.unnormalize_in_place(&mut rows);
    assert!(max_abs_diff(&rows, &data) < 1e-6);
    assert_eq!(
        norm.constant_dims().collect::<Vec<_>>(),
        vec![(1, 3.0), (2, 1.0)]
    );

    // The tensor path agrees with the host path.
    let device = Device::flex();
    let t = tensor::<2>(&[3, 3], data.to_vec(), &device);
    let mut host = data.to_vec();
    norm.normalize_in_place(&mut host);
    let normalized = norm.normalize(t);
    assert_eq!(values(normalized.clone()), host);
    assert!(max_abs_diff(&values(norm.unnormalize(normalized)), &data) < 1e-6);
}

#[test]
fn a_minimum_range_widens_only_the_narrow_dimensions_about_their_midpoint() {
    // dim 0 spans [0, 4] (wider than its floor 1), dim 1 spans [0.9, 1.1] (floor 2), dim 2
    // is constant 5 (floor 0: the reference's constant rule).
    let data = [0.0, 0.9, 5.0, 4.0, 1.1, 5.0];
    let floored = LinearNormalizer::fit_limits_with_min_range(&data, 3, &[1.0, 2.0, 0.0]);
    let plain = LinearNormalizer::fit_limits(&data, 3);
    assert_eq!(floored.scale[0], plain.scale[0]);
    assert_eq!(floored.offset[0], plain.offset[0]);
    assert_eq!((floored.scale[2], floored.offset[2]), (1.0, -5.0));
    // Range 2 about the midpoint 1: [0, 2] -> [-1, 1], so the data lands on ±0.1.
    let mut rows = data.to_vec();
    floored.normalize_in_place(&mut rows);
    assert!(
        (rows[1] + 0.1).abs() < 1e-6 && (rows[4] - 0.1).abs() < 1e-6,
        "{rows:?}"
    );
    assert!(
        (plain.scale[1] - 10.0).abs() < 1e-4,
        "plain limits stretch it tenfold"
    );
    floored.unnormalize_in_place(&mut rows);
    assert!(max_abs_diff(&rows, &data) < 1e-6);
}

#[test]
fn normalizer_round_trips_through_json_unchanged() {
    let data = pseudo_random(40, 5);
    let norm = LinearNormalizer::fit_limits(&data, 4);
    let json = serde_json::to_string(&norm).unwrap();
    let back: LinearNormalizer = serde_json::from_str(&json).unwrap();
    assert_eq!(back, norm);
    let single = LinearNormalizer::fit_limits(&[1.0, 2.0], 2);
    assert_eq!(single.input_stats.std, vec![0.0, 0.0]);
    assert!(serde_json::to_string(&single).is_ok());
}

#[test]
fn ema_decay_follows_the_reference_warmup() {
    let c = EmaConfig::new();
    assert_eq!(c.decay(0), 0.0);
    assert_eq!(c.decay(1), 0.0);
    assert!((c.decay(2) - (1.0 - 2f64.powf(-0.75))).abs() < 1e-12);
    assert!((c.decay(101) - 0.968_66).abs() < 1e-4); // ≈ 0.969 after 100 warm steps
    assert!((c.decay(10_001) - 0.999).abs() < 1e-5);
    assert_eq!(c.decay(1_000_000), 0.9999);
    let delayed = EmaConfig::new().with_update_after_step(10);
    assert_eq!(delayed.decay(11), 0.0);
    assert!(delayed.decay(12) > 0.0);
}

fn weight(m: &Linear) -> Vec<f32> {
    values(m.weight.val())
}

#[test]
fn ema_blends_parameters_with_the_scheduled_decay() {
    let device = Device::flex().autodiff();
    device.seed(1);
    let model = LinearConfig::new(3, 2).init(&device);
    let config = EmaConfig::new();
    let mut ema = config.init(&model);
    assert!(!ema.model().weight.val().is_autodiff());

    // Three "training steps": the model's weights change between EMA updates.
    let mut expected = weight(&model);
    let mut current = model;
    for k in 0..3u64 {
        let shifted = current.weight.clone().map(|w| w.add_scalar(0.5));
        current.weight = shifted;
        let theta = weight(&current);
        let d = config.decay(k) as f32;
        expected = expected
            .iter()
            .zip(&theta)
            .map(|(e, t)| if d == 0.0 { *t } else { e * d + t * (1.0 - d) })
            .collect();
        ema.step(&current);
        assert_eq!(ema.optimization_step(), k + 1);
        assert!(
            max_abs_diff(&weight(ema.model()), &expected) < 1e-6,
            "after {} updates",
            k + 1
        );
    }
    // After two copies the third update actually averages.
    assert!(max_abs_diff(&weight(ema.model()), &weight(&current)) > 0.1);
    assert!(ema.decay() > 0.5);
    assert_eq!(ema.model().num_params(), current.num_params());
}

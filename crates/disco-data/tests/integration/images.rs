//! Image features: PNG frames in LeRobot's `image` struct column, read back pixel for pixel,
//! with LeRobot-style per-channel stats, carried by concat, and clear errors for bad input.

use std::path::Path;
use std::sync::Arc;

use arrow_array::{Array, ArrayRef, BinaryArray, RecordBatch, StringArray, StructArray};
use arrow_schema::{DataType, Field, Fields};
use disco_data::{
    DataError, Dataset, DatasetSpec, DatasetWriter, EpisodeBuffer, FeatureSpec, ImageView,
    RgbImage, WriteOptions, ACTION, STATS_PATH,
};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;

const STATIC: &str = "observation.images.static";
const GRIPPER: &str = "observation.images.gripper";
const DATA: &str = "data/chunk-000/file-000.parquet";

fn spec() -> DatasetSpec {
    DatasetSpec::new(30)
        .with_feature(FeatureSpec::float32(ACTION, 2))
        .with_feature(FeatureSpec::image(STATIC, 6, 4)) // 6 high, 4 wide
        .with_feature(FeatureSpec::image(GRIPPER, 3, 3))
}

/// A frame of `w`×`h` whose bytes depend on (episode, frame, position): every pixel differs.
fn pattern(w: usize, h: usize, e: usize, t: usize) -> RgbImage {
    let mut img = RgbImage::new(w, h);
    for (i, v) in img.rgb.iter_mut().enumerate() {
        *v = ((i * 7 + t * 31 + e * 101) % 256) as u8;
    }
    img
}

fn episode(spec: &DatasetSpec, e: usize, len: usize) -> (EpisodeBuffer, Vec<[RgbImage; 2]>) {
    let mut b = EpisodeBuffer::new(spec, "play");
    let mut frames = Vec::new();
    for t in 0..len {
        let imgs = [pattern(4, 6, e, t), pattern(3, 3, e, t + 1)];
        b.push_frame_with_images(
            &[&[e as f32, t as f32]],
            &[],
            &[imgs[0].view(), imgs[1].view()],
        )
        .unwrap();
        frames.push(imgs);
    }
    (b, frames)
}

/// Writes episodes of the given lengths; returns every frame's images in dataset order.
fn write(dir: &Path, lens: &[usize]) -> Vec<[RgbImage; 2]> {
    let spec = spec();
    let mut w = DatasetWriter::create(dir, spec.clone()).unwrap();
    let mut all = Vec::new();
    for (e, &n) in lens.iter().enumerate() {
        let (b, frames) = episode(&spec, e, n);
        assert_eq!(b.image(STATIC, n - 1).unwrap(), frames[n - 1][0]);
        w.add_episode(&b).unwrap();
        all.extend(frames);
    }
    w.finish().unwrap();
    all
}

#[test]
fn images_round_trip_pixel_for_pixel() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let frames = write(&dir, &[5, 3]);
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.spec(), &spec());
    assert_eq!(ds.num_frames(), 8);
    for (i, imgs) in frames.iter().enumerate() {
        assert_eq!(ds.image(STATIC, i).unwrap(), imgs[0], "frame {i}");
        assert_eq!(ds.image(GRIPPER, i).unwrap(), imgs[1], "frame {i}");
    }
    // A range across the episode boundary (two row groups).
    let got = ds.images(STATIC, 3..7).unwrap();
    let want: Vec<RgbImage> = frames[3..7].iter().map(|f| f[0].clone()).collect();
    assert_eq!(got, want);
    assert_eq!(ds.require_f32(ACTION).unwrap().row(6), &[1.0, 1.0]);

    // info.json describes the images as LeRobot does.
    let info: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("meta/info.json")).unwrap())
            .unwrap();
    assert_eq!(
        info["features"][STATIC],
        serde_json::json!({"dtype": "image", "shape": [6, 4, 3],
                           "names": ["height", "width", "channels"]})
    );

    // The data column is HF datasets' Image type: struct<bytes: binary, path: string>.
    let file = std::fs::File::open(dir.join(DATA)).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let field = reader.schema().field_with_name(STATIC).unwrap().clone();
    let image_type = DataType::Struct(Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ]));
    assert_eq!(field.data_type(), &image_type);
    let batch = reader.build().unwrap().next().unwrap().unwrap();
    let col = batch
        .column_by_name(STATIC)
        .unwrap()
        .as_any()
        .downcast_ref::<StructArray>()
        .unwrap();
    let bytes = col
        .column_by_name("bytes")
        .unwrap()
        .as_any()
        .downcast_ref::<BinaryArray>()
        .unwrap();
    assert!(bytes.value(0).starts_with(b"\x89PNG\r\n\x1a\n"));
    assert_eq!(col.column_by_name("path").unwrap().null_count(), col.len());
    assert_eq!(
        ds.image_pngs(STATIC, 0..1).unwrap()[0],
        bytes.value(0).to_vec()
    );

    // Bad requests are errors, not panics.
    let e = ds.image(STATIC, 8).unwrap_err().to_string();
    assert!(e.contains("out of range"), "{e}");
    let e = ds.image(ACTION, 0).unwrap_err().to_string();
    assert!(e.contains("no image feature 'action'"), "{e}");
}

#[test]
fn image_stats_are_lerobots_per_channel_stats_on_0_1() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let spec = DatasetSpec::new(30)
        .with_feature(FeatureSpec::float32(ACTION, 1))
        .with_feature(FeatureSpec::image(STATIC, 1, 2));
    let mut w = DatasetWriter::create(&dir, spec.clone()).unwrap();
    // Episode 0: one frame, pixels (255, 0, 51) and (0, 0, 51).
    // Episode 1: one frame, pixels (255, 0, 102) twice.
    for px in [[255u8, 0, 51, 0, 0, 51], [255, 0, 102, 255, 0, 102]] {
        let mut b = EpisodeBuffer::new(&spec, "t");
        b.push_frame_with_images(&[&[0.0]], &[], &[ImageView::new(2, 1, &px)])
            .unwrap();
        w.add_episode(&b).unwrap();
    }
    w.finish().unwrap();
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(STATS_PATH)).unwrap()).unwrap();
    let s = &stats[STATIC];
    // Red: 1, 0, 1, 1 -> mean 0.75, std sqrt(0.1875). Green: all 0. Blue: 0.2, 0.2, 0.4, 0.4.
    assert_eq!(s["min"], serde_json::json!([[[0.0]], [[0.0]], [[0.2]]]));
    assert_eq!(s["max"], serde_json::json!([[[1.0]], [[0.0]], [[0.4]]]));
    assert_eq!(s["count"], serde_json::json!([2]));
    let mean: Vec<f64> = (0..3)
        .map(|c| s["mean"][c][0][0].as_f64().unwrap())
        .collect();
    let std: Vec<f64> = (0..3)
        .map(|c| s["std"][c][0][0].as_f64().unwrap())
        .collect();
    for (got, want) in mean.iter().zip([0.75, 0.0, 0.3]) {
        assert!((got - want).abs() < 1e-12, "mean {mean:?}");
    }
    for (got, want) in std.iter().zip([0.1875f64.sqrt(), 0.0, 0.1]) {
        assert!((got - want).abs() < 1e-12, "std {std:?}");
    }
    let ds = Dataset::open(&dir).unwrap();
    let st = ds.stats().get(STATIC).unwrap();
    assert_eq!((st.shape.as_slice(), st.count), (&[3, 1, 1][..], 2));
    // Per-episode stats in meta/episodes are nested the same way.
    let file = std::fs::File::open(dir.join("meta/episodes/chunk-000/file-000.parquet")).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let f = reader
        .schema()
        .field_with_name(&format!("stats/{STATIC}/mean"))
        .unwrap()
        .clone();
    assert_eq!(
        f.data_type().to_string(),
        "List(List(List(Float64)))",
        "{:?}",
        f.data_type()
    );
}

#[test]
fn concat_carries_images() {
    let root = tempfile::tempdir().unwrap();
    let (a, b) = (root.path().join("a"), root.path().join("b"));
    let mut frames = write(&a, &[4, 2]);
    frames.extend(write(&b, &[3]));
    let (da, db) = (Dataset::open(&a).unwrap(), Dataset::open(&b).unwrap());
    let merged = root.path().join("merged");
    let s = disco_data::concat(&[&da, &db], &merged, WriteOptions::default()).unwrap();
    assert_eq!((s.total_episodes, s.total_frames), (3, 9));
    let m = Dataset::open(&merged).unwrap();
    let got = m.images(GRIPPER, 0..9).unwrap();
    let want: Vec<RgbImage> = frames.iter().map(|f| f[1].clone()).collect();
    assert_eq!(got, want);
    assert_eq!(m.image(STATIC, 7).unwrap(), frames[7][0]);
    // The merged stats are the stats of all frames (here: equal to a direct write of them).
    let direct = root.path().join("direct");
    let spec = spec();
    let mut w = DatasetWriter::create(&direct, spec.clone()).unwrap();
    for (e, n) in [(0, 4), (1, 2), (0, 3)] {
        w.add_episode(&episode(&spec, e, n).0).unwrap();
    }
    w.finish().unwrap();
    let d = Dataset::open(&direct).unwrap();
    let (x, y) = (
        m.stats().get(STATIC).unwrap(),
        d.stats().get(STATIC).unwrap(),
    );
    assert_eq!((&x.min, &x.max, x.count), (&y.min, &y.max, y.count));
    for c in 0..3 {
        assert!((x.mean[c] - y.mean[c]).abs() < 1e-12);
        assert!((x.std[c] - y.std[c]).abs() < 1e-12);
    }
    // An image of another size is another layout.
    let other = root.path().join("other");
    let spec2 = DatasetSpec::new(30)
        .with_feature(FeatureSpec::float32(ACTION, 2))
        .with_feature(FeatureSpec::image(STATIC, 4, 6))
        .with_feature(FeatureSpec::image(GRIPPER, 3, 3));
    let mut w = DatasetWriter::create(&other, spec2.clone()).unwrap();
    let mut ep = EpisodeBuffer::new(&spec2, "t");
    let (s6, g3) = (RgbImage::new(6, 4), RgbImage::new(3, 3));
    ep.push_frame_with_images(&[&[0.0, 0.0]], &[], &[s6.view(), g3.view()])
        .unwrap();
    w.add_episode(&ep).unwrap();
    w.finish().unwrap();
    let err = disco_data::concat(
        &[&da, &Dataset::open(&other).unwrap()],
        &root.path().join("bad"),
        WriteOptions::default(),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.contains("observation.images.static image 6×4") && err.contains("image 4×6"),
        "{err}"
    );
}

#[test]
fn wrong_images_are_rejected_naming_the_feature() {
    let spec = spec();
    let mut b = EpisodeBuffer::new(&spec, "t");
    let (ok_s, ok_g) = (RgbImage::new(4, 6), RgbImage::new(3, 3));
    b.push_frame_with_images(&[&[0.0, 0.0]], &[], &[ok_s.view(), ok_g.view()])
        .unwrap();
    let big = RgbImage::new(6, 4); // transposed
    let e = b
        .push_frame_with_images(&[&[0.0, 0.0]], &[], &[big.view(), ok_g.view()])
        .unwrap_err();
    assert!(matches!(e, DataError::Episode(_)));
    let e = e.to_string();
    assert!(
        e.contains("'observation.images.static' is 6×4 (width×height), the spec declares 4×6"),
        "{e}"
    );
    let short = [0u8; 20];
    let e = b
        .push_frame_with_images(
            &[&[0.0, 0.0]],
            &[],
            &[ok_s.view(), ImageView::new(3, 3, &short)],
        )
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("'observation.images.gripper' has 20 bytes"),
        "{e}"
    );
    // The float-only push names the image features it is missing.
    let e = b.push_frame(&[&[0.0, 0.0]]).unwrap_err().to_string();
    assert!(
        e.contains("observation.images.static, observation.images.gripper"),
        "{e}"
    );
    assert_eq!(b.len(), 1, "rejected frames leave the buffer unchanged");
    assert!(b.image_png(STATIC, 1).is_none());
}

/// Replaces the PNG of `row` of the image column `name` in the data file.
fn replace_png(dir: &Path, name: &str, row: usize, png: &[u8]) {
    let path = dir.join(DATA);
    let file = std::fs::File::open(&path).unwrap();
    let reader = ParquetRecordBatchReaderBuilder::try_new(file).unwrap();
    let schema = reader.schema().clone();
    let batches: Vec<RecordBatch> = reader.build().unwrap().map(Result::unwrap).collect();
    let mut w = ArrowWriter::try_new(std::fs::File::create(&path).unwrap(), schema, None).unwrap();
    let mut at = 0;
    for batch in batches {
        let idx = batch.schema().index_of(name).unwrap();
        let col = batch
            .column(idx)
            .as_any()
            .downcast_ref::<StructArray>()
            .unwrap();
        let bytes = col
            .column_by_name("bytes")
            .unwrap()
            .as_any()
            .downcast_ref::<BinaryArray>()
            .unwrap();
        let rows: Vec<&[u8]> = (0..bytes.len())
            .map(|i| if at + i == row { png } else { bytes.value(i) })
            .collect();
        let new_col = StructArray::new(
            col.fields().clone(),
            vec![
                Arc::new(BinaryArray::from(rows)) as ArrayRef,
                Arc::new(StringArray::new_null(bytes.len())),
            ],
            None,
        );
        let mut cols = batch.columns().to_vec();
        cols[idx] = Arc::new(new_col);
        at += batch.num_rows();
        w.write(&RecordBatch::try_new(batch.schema(), cols).unwrap())
            .unwrap();
    }
    w.close().unwrap();
}

#[test]
fn corrupt_or_wrong_size_pngs_give_errors_naming_file_and_feature() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    let frames = write(&dir, &[5]);
    replace_png(&dir, STATIC, 3, b"\x89PNG\r\n\x1a\nnot really");
    let small = RgbImage {
        width: 2,
        height: 2,
        rgb: vec![9; 12],
    }
    .to_png(disco_io::PngCompression::Default)
    .unwrap();
    replace_png(&dir, GRIPPER, 1, &small);
    // Opening does not read images; the good frames still read back.
    let ds = Dataset::open(&dir).unwrap();
    assert_eq!(ds.image(STATIC, 2).unwrap(), frames[2][0]);
    let e = ds.image(STATIC, 3).unwrap_err().to_string();
    assert!(
        e.contains(DATA)
            && e.contains("image feature 'observation.images.static', frame 3: not a readable PNG"),
        "{e}"
    );
    let e = ds.images(GRIPPER, 0..5).unwrap_err().to_string();
    assert!(
        e.contains(DATA)
            && e.contains(
                "'observation.images.gripper', frame 1: the PNG is 2×2, info.json declares 3×3"
            ),
        "{e}"
    );
    // Copying the episode (concat) checks every image.
    let e = ds.episode_buffer(0).unwrap_err().to_string();
    assert!(e.contains("observation.images.static"), "{e}");
    let merged = root.path().join("merged");
    assert!(disco_data::concat(&[&ds], &merged, WriteOptions::default()).is_err());
    assert!(!merged.exists());
}

#[test]
fn a_declared_image_column_that_is_missing_or_not_an_image_is_an_error_at_open() {
    let root = tempfile::tempdir().unwrap();
    let dir = root.path().join("ds");
    write(&dir, &[2]);
    let info_path = dir.join("meta/info.json");
    let text = std::fs::read_to_string(&info_path).unwrap();
    let mut info: serde_json::Value = serde_json::from_str(&text).unwrap();
    // Declare the float column `action` to be an image: its column is not a struct.
    let f = info["features"].as_object_mut().unwrap();
    f.insert(
        ACTION.into(),
        serde_json::json!({"dtype": "image", "shape": [1, 1, 3], "names": null}),
    );
    f.insert(
        "observation.images.wrist".into(),
        serde_json::json!({"dtype": "image", "shape": [8, 8, 3], "names": null}),
    );
    std::fs::write(&info_path, serde_json::to_string(&info).unwrap()).unwrap();
    let e = Dataset::open(&dir).unwrap_err().to_string();
    assert!(
        e.contains(DATA) && e.contains("column 'action' holds") && e.contains("declares an image"),
        "{e}"
    );
    let f = info["features"].as_object_mut().unwrap();
    f.insert(
        ACTION.into(),
        serde_json::json!({"dtype": "float32", "shape": [2], "names": null}),
    );
    std::fs::write(&info_path, serde_json::to_string(&info).unwrap()).unwrap();
    let e = Dataset::open(&dir).unwrap_err().to_string();
    assert!(
        e.contains(DATA) && e.contains("missing column 'observation.images.wrist'"),
        "{e}"
    );
}

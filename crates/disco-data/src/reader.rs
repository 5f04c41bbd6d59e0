//! Loading a LeRobot v3.0 dataset into memory.
//!
//! Each feature becomes one contiguous row-major `[frame, dim]` Vec (what a trainer gathers
//! windows from), with episode boundaries, task strings and behaviour segments alongside.
//! Everything `meta/info.json` promises is checked against the files (counts, shapes,
//! contiguous `index`, `episode_index`/`frame_index` consistent with the episodes table), and
//! every failure names the offending file.
//!
//! Image features are the exception to "into memory": `open` checks that their columns exist
//! with an image type but does not load them (a camera dataset is mostly PNG bytes, and most
//! consumers train on the vectors). [`Dataset::image`] and [`Dataset::images`] read and
//! decode frames on request, touching only the row groups that hold them.

use std::ops::Range;
use std::path::{Path, PathBuf};

use crate::columns::{
    column, extend_f32, extend_i64, i64_values, read_parquet, read_parquet_without, read_png_rows,
    string_list_values,
};
use crate::episode::{EpisodeBuffer, ImageColumn, SegmentRun};
use crate::error::{DataError, Result};
use crate::image::{decode_png, RgbImage};
use crate::info::{format_path, Info, EPISODES_DIR, INFO_PATH, STATS_PATH, TASKS_PATH};
use crate::spec::{
    DatasetSpec, Dtype, FeatureSpec, EPISODE_INDEX, FRAME_INDEX, INDEX, SEGMENT_INDEX,
    SEGMENT_LABEL, TASK_INDEX, TIMESTAMP,
};
use crate::stats::{DatasetStats, FeatureStats};
use crate::tasks::read_tasks;

/// One episode: its frames are `start..end` in the dataset-global frame order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EpisodeInfo {
    pub index: usize,
    pub start: usize,
    pub end: usize,
    /// Task strings from the episodes table (one for DiSCo datasets).
    pub tasks: Vec<String>,
}

impl EpisodeInfo {
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }

    pub fn frames(&self) -> std::ops::Range<usize> {
        self.start..self.end
    }
}

/// One behaviour segment: frames `start..end` (dataset-global) of one episode, one label.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Segment {
    /// The `segment_index` column value.
    pub index: usize,
    pub episode: usize,
    /// Index into [`Dataset::segment_labels`].
    pub label: usize,
    pub start: usize,
    pub end: usize,
}

impl Segment {
    pub fn len(&self) -> usize {
        self.end - self.start
    }

    pub fn is_empty(&self) -> bool {
        self.end == self.start
    }

    /// The segment's last frame (dataset-global), e.g. a goal image for its behaviour.
    pub fn final_frame(&self) -> usize {
        self.end - 1
    }
}

/// A feature's values: `values[frame * dim .. (frame + 1) * dim]` is one frame.
#[derive(Clone, Copy, Debug)]
pub struct FeatureView<'a, T> {
    pub spec: &'a FeatureSpec,
    pub values: &'a [T],
}

impl<'a, T> FeatureView<'a, T> {
    pub fn dim(&self) -> usize {
        self.spec.dim
    }

    pub fn row(&self, frame: usize) -> &'a [T] {
        let d = self.spec.dim;
        &self.values[frame * d..(frame + 1) * d]
    }
}

/// The frames `start..end` (dataset-global) live in the data file `path`.
#[derive(Clone, Debug)]
struct DataFileSpan {
    path: PathBuf,
    start: usize,
    end: usize,
}

/// A dataset loaded into memory (image features excepted: they are read on request).
#[derive(Clone, Debug)]
pub struct Dataset {
    root: PathBuf,
    data_files: Vec<DataFileSpan>,
    spec: DatasetSpec,
    tasks: Vec<String>,
    episodes: Vec<EpisodeInfo>,
    f32_cols: Vec<Vec<f32>>,
    i64_cols: Vec<Vec<i64>>,
    timestamps: Vec<f32>,
    task_index: Vec<i64>,
    segments: Vec<Segment>,
    stats: DatasetStats,
}

fn parquet_files(dir: &Path) -> Result<Vec<PathBuf>> {
    // LeRobot globs `<dir>/*/*.parquet`, sorted.
    let mut out = Vec::new();
    let chunks = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    for chunk in chunks {
        let chunk = chunk.map_err(|e| DataError::io(dir, e))?.path();
        if !chunk.is_dir() {
            continue;
        }
        for f in std::fs::read_dir(&chunk).map_err(|e| DataError::io(&chunk, e))? {
            let f = f.map_err(|e| DataError::io(&chunk, e))?.path();
            if f.extension().is_some_and(|e| e == "parquet") {
                out.push(f);
            }
        }
    }
    out.sort();
    if out.is_empty() {
        return Err(DataError::Missing {
            path: dir.join("chunk-000/file-000.parquet"),
        });
    }
    Ok(out)
}

/// Episode rows plus where their data lives.
struct EpisodeRow {
    info: EpisodeInfo,
    chunk: usize,
    file: usize,
}

fn read_episodes(root: &Path, info: &Info) -> Result<Vec<EpisodeRow>> {
    let mut rows = Vec::new();
    for path in parquet_files(&root.join(EPISODES_DIR))? {
        for batch in read_parquet(&path)? {
            let get = |name: &str| -> Result<Vec<i64>> {
                i64_values(column(&batch, name, &path)?, name, &path)
            };
            let index = get(EPISODE_INDEX)?;
            let length = get("length")?;
            let from = get("dataset_from_index")?;
            let to = get("dataset_to_index")?;
            let chunk = get("data/chunk_index")?;
            let file = get("data/file_index")?;
            let tasks = string_list_values(column(&batch, "tasks", &path)?, "tasks", &path)?;
            for i in 0..index.len() {
                let neg = [index[i], length[i], from[i], to[i], chunk[i], file[i]]
                    .iter()
                    .any(|&v| v < 0);
                if neg || to[i] - from[i] != length[i] {
                    return Err(DataError::invalid(
                        &path,
                        format!(
                            "episode {}: length {} but dataset_from_index..dataset_to_index is {}..{}",
                            index[i], length[i], from[i], to[i]
                        ),
                    ));
                }
                rows.push(EpisodeRow {
                    info: EpisodeInfo {
                        index: index[i] as usize,
                        start: from[i] as usize,
                        end: to[i] as usize,
                        tasks: tasks[i].clone(),
                    },
                    chunk: chunk[i] as usize,
                    file: file[i] as usize,
                });
            }
        }
    }
    rows.sort_by_key(|r| r.info.index);
    let info_path = root.join(INFO_PATH);
    if rows.len() != info.total_episodes {
        return Err(DataError::invalid(
            &info_path,
            format!(
                "total_episodes is {} but meta/episodes lists {}",
                info.total_episodes,
                rows.len()
            ),
        ));
    }
    let mut expected_start = 0;
    for (pos, r) in rows.iter().enumerate() {
        if r.info.index != pos {
            return Err(DataError::invalid(
                root.join(EPISODES_DIR),
                format!(
                    "episode indices are not 0..{} (found {} at position {pos})",
                    rows.len(),
                    r.info.index
                ),
            ));
        }
        if r.info.start != expected_start {
            return Err(DataError::invalid(
                root.join(EPISODES_DIR),
                format!(
                    "episode {pos} starts at frame {} instead of {expected_start}",
                    r.info.start
                ),
            ));
        }
        expected_start = r.info.end;
    }
    if expected_start != info.total_frames {
        return Err(DataError::invalid(
            &info_path,
            format!(
                "total_frames is {} but the episodes cover {expected_start} frames",
                info.total_frames
            ),
        ));
    }
    Ok(rows)
}

impl Dataset {
    /// Loads the dataset at `root`, checking it against its `meta/info.json`.
    pub fn open(root: impl AsRef<Path>) -> Result<Dataset> {
        let root = root.as_ref().to_path_buf();
        if !root.is_dir() {
            return Err(DataError::Missing { path: root });
        }
        let info_path = root.join(INFO_PATH);
        let info = Info::read(&info_path)?;
        let spec = info.to_spec(&info_path)?;
        let tasks_path = root.join(TASKS_PATH);
        let tasks = read_tasks(&tasks_path)?;
        if tasks.len() != info.total_tasks {
            return Err(DataError::invalid(
                &info_path,
                format!(
                    "total_tasks is {} but meta/tasks.parquet lists {}",
                    info.total_tasks,
                    tasks.len()
                ),
            ));
        }
        let rows = read_episodes(&root, &info)?;

        let n = info.total_frames;
        let mut ds = Dataset {
            root: root.clone(),
            data_files: Vec::new(),
            f32_cols: spec
                .features_of(Dtype::Float32)
                .map(|f| Vec::with_capacity(n * f.dim))
                .collect(),
            i64_cols: spec
                .features_of(Dtype::Int64)
                .map(|f| Vec::with_capacity(n * f.dim))
                .collect(),
            spec,
            tasks,
            episodes: Vec::with_capacity(rows.len()),
            timestamps: Vec::with_capacity(n),
            task_index: Vec::with_capacity(n),
            segments: Vec::new(),
            stats: DatasetStats::default(),
        };
        let mut seg_index: Vec<i64> = Vec::new();
        let mut seg_label: Vec<i64> = Vec::new();

        // Data files in the order their episodes reference them.
        let mut files: Vec<(usize, usize)> = Vec::new();
        for r in &rows {
            if files.last() != Some(&(r.chunk, r.file)) {
                if files.contains(&(r.chunk, r.file)) {
                    return Err(DataError::invalid(
                        root.join(EPISODES_DIR),
                        format!(
                            "episodes of data file chunk {} file {} are not consecutive",
                            r.chunk, r.file
                        ),
                    ));
                }
                files.push((r.chunk, r.file));
            }
        }
        let mut checker = RowChecker {
            rows: &rows,
            pos: 0,
            ep: 0,
        };
        let image_names: Vec<String> = ds
            .spec
            .features_of(Dtype::Image)
            .map(|f| f.name.clone())
            .collect();
        let image_names: Vec<&str> = image_names.iter().map(String::as_str).collect();
        for (chunk, file) in files {
            let rel = format_path(
                &info.data_path,
                &[("chunk_index", chunk), ("file_index", file)],
            )
            .map_err(|m| DataError::invalid(&info_path, format!("data_path: {m}")))?;
            let path = root.join(rel);
            let expected_rows: usize = rows
                .iter()
                .filter(|r| (r.chunk, r.file) == (chunk, file))
                .map(|r| r.info.len())
                .sum();
            let first = checker.pos;
            for batch in read_parquet_without(&path, &image_names)? {
                ds.append_batch(&batch, &path, &mut seg_index, &mut seg_label)?;
                let idx = i64_values(column(&batch, INDEX, &path)?, INDEX, &path)?;
                let ep = i64_values(column(&batch, EPISODE_INDEX, &path)?, EPISODE_INDEX, &path)?;
                let fr = i64_values(column(&batch, FRAME_INDEX, &path)?, FRAME_INDEX, &path)?;
                checker.check(&idx, &ep, &fr, &path)?;
            }
            if checker.pos - first != expected_rows {
                return Err(DataError::invalid(
                    &path,
                    format!(
                        "holds {} rows, the episodes table assigns it {expected_rows}",
                        checker.pos - first
                    ),
                ));
            }
            ds.data_files.push(DataFileSpan {
                path,
                start: first,
                end: checker.pos,
            });
        }
        if let Some(&bad) = ds
            .task_index
            .iter()
            .find(|&&t| t < 0 || t as usize >= ds.tasks.len())
        {
            return Err(DataError::invalid(
                &tasks_path,
                format!(
                    "data uses task_index {bad}, but only {} tasks are listed",
                    ds.tasks.len()
                ),
            ));
        }
        ds.episodes = rows.into_iter().map(|r| r.info).collect();
        if ds.spec.segment_labels.is_some() {
            ds.segments = build_segments(
                &ds.episodes,
                &seg_index,
                &seg_label,
                ds.segment_labels().len(),
            )
            .map_err(|m| DataError::invalid(root.join("data"), m))?;
        }
        let stats_path = root.join(STATS_PATH);
        ds.stats = if stats_path.exists() {
            let stats = DatasetStats::read(&stats_path)?;
            for f in &ds.spec.features {
                match stats.get(&f.name) {
                    Some(s) if s.dim() == f.stats_dim() => {}
                    Some(s) => {
                        return Err(DataError::invalid(
                            &stats_path,
                            format!(
                                "stats of '{}' have {} dims, the feature has {}",
                                f.name,
                                s.dim(),
                                f.stats_dim()
                            ),
                        ))
                    }
                    None => {
                        return Err(DataError::invalid(
                            &stats_path,
                            format!("no stats for '{}'", f.name),
                        ))
                    }
                }
            }
            stats
        } else {
            ds.compute_stats()
        };
        Ok(ds)
    }

    fn append_batch(
        &mut self,
        batch: &arrow_array::RecordBatch,
        path: &Path,
        seg_index: &mut Vec<i64>,
        seg_label: &mut Vec<i64>,
    ) -> Result<()> {
        let (mut fi, mut ii) = (0, 0);
        for f in &self.spec.features {
            match f.dtype {
                Dtype::Float32 => {
                    let col = column(batch, &f.name, path)?;
                    extend_f32(&mut self.f32_cols[fi], col, f.dim, &f.name, path)?;
                    fi += 1;
                }
                Dtype::Int64 => {
                    let col = column(batch, &f.name, path)?;
                    extend_i64(&mut self.i64_cols[ii], col, f.dim, &f.name, path)?;
                    ii += 1;
                }
                // Checked and left out by `read_parquet_without`; read on request.
                Dtype::Image => {}
            }
        }
        extend_f32(
            &mut self.timestamps,
            column(batch, TIMESTAMP, path)?,
            1,
            TIMESTAMP,
            path,
        )?;
        extend_i64(
            &mut self.task_index,
            column(batch, TASK_INDEX, path)?,
            1,
            TASK_INDEX,
            path,
        )?;
        if self.spec.segment_labels.is_some() {
            extend_i64(
                seg_index,
                column(batch, SEGMENT_INDEX, path)?,
                1,
                SEGMENT_INDEX,
                path,
            )?;
            extend_i64(
                seg_label,
                column(batch, SEGMENT_LABEL, path)?,
                1,
                SEGMENT_LABEL,
                path,
            )?;
        }
        Ok(())
    }

    /// Where the dataset was loaded from.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The spec recorded in `meta/info.json`.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    pub fn num_frames(&self) -> usize {
        self.timestamps.len()
    }

    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    pub fn episodes(&self) -> &[EpisodeInfo] {
        &self.episodes
    }

    /// Task strings; frame `i` has task `tasks()[task_index()[i]]`.
    pub fn tasks(&self) -> &[String] {
        &self.tasks
    }

    pub fn task_index(&self) -> &[i64] {
        &self.task_index
    }

    pub fn timestamps(&self) -> &[f32] {
        &self.timestamps
    }

    /// The behaviour-label vocabulary (empty without segment labels).
    pub fn segment_labels(&self) -> &[String] {
        self.spec.segment_labels.as_deref().unwrap_or(&[])
    }

    /// All segments, in frame order.
    pub fn segments(&self) -> &[Segment] {
        &self.segments
    }

    /// The segment containing `frame`.
    pub fn segment_at(&self, frame: usize) -> Option<&Segment> {
        let i = self.segments.partition_point(|s| s.end <= frame);
        self.segments.get(i).filter(|s| s.start <= frame)
    }

    /// A `float32` feature's values.
    pub fn f32_feature(&self, name: &str) -> Option<FeatureView<'_, f32>> {
        let slot = self.spec.slot(name, Dtype::Float32)?;
        Some(FeatureView {
            spec: self.spec.feature(name)?,
            values: &self.f32_cols[slot],
        })
    }

    /// An `int64` feature's values.
    pub fn i64_feature(&self, name: &str) -> Option<FeatureView<'_, i64>> {
        let slot = self.spec.slot(name, Dtype::Int64)?;
        Some(FeatureView {
            spec: self.spec.feature(name)?,
            values: &self.i64_cols[slot],
        })
    }

    /// Like [`Dataset::f32_feature`], with an error naming the dataset when it is missing.
    pub fn require_f32(&self, name: &str) -> Result<FeatureView<'_, f32>> {
        self.f32_feature(name).ok_or_else(|| {
            DataError::invalid(
                self.root.join(INFO_PATH),
                format!("no float32 feature '{name}'"),
            )
        })
    }

    /// Calls `f(frame, png, file)` for every frame in `frames` of the image feature `name`,
    /// in order, reading only the row groups that hold them.
    fn for_each_png(
        &self,
        name: &str,
        frames: Range<usize>,
        mut f: impl FnMut(usize, &[u8], &Path) -> Result<()>,
    ) -> Result<()> {
        if self.spec.slot(name, Dtype::Image).is_none() {
            return Err(DataError::invalid(
                self.root.join(INFO_PATH),
                format!("no image feature '{name}'"),
            ));
        }
        if frames.start > frames.end || frames.end > self.num_frames() {
            return Err(DataError::Argument(format!(
                "frames {frames:?} of '{name}' out of range (the dataset has {})",
                self.num_frames()
            )));
        }
        for file in &self.data_files {
            let (a, b) = (frames.start.max(file.start), frames.end.min(file.end));
            if a >= b {
                continue;
            }
            read_png_rows(
                &file.path,
                name,
                a - file.start..b - file.start,
                |row, png| f(file.start + row, png, &file.path),
            )?;
        }
        Ok(())
    }

    /// The PNG files of frames `frames` of the image feature `name`, as stored.
    pub fn image_pngs(&self, name: &str, frames: Range<usize>) -> Result<Vec<Vec<u8>>> {
        let mut out = Vec::with_capacity(frames.len());
        self.for_each_png(name, frames, |_, png, _| {
            out.push(png.to_vec());
            Ok(())
        })?;
        Ok(out)
    }

    /// Frames `frames` (dataset-global) of the image feature `name`, decoded to RGB. A frame
    /// that is not a PNG of the declared size is an error naming the file, feature and frame.
    pub fn images(&self, name: &str, frames: Range<usize>) -> Result<Vec<RgbImage>> {
        let mut out = Vec::with_capacity(frames.len());
        self.for_each_png(name, frames, |frame, png, path| {
            out.push(self.decode_checked(name, frame, png, path)?);
            Ok(())
        })?;
        Ok(out)
    }

    /// Frame `frame` (dataset-global) of the image feature `name`, decoded to RGB.
    pub fn image(&self, name: &str, frame: usize) -> Result<RgbImage> {
        let mut v = self.images(name, frame..frame + 1)?;
        v.pop()
            .ok_or_else(|| DataError::Argument(format!("frame {frame} of '{name}' not found")))
    }

    fn decode_checked(
        &self,
        name: &str,
        frame: usize,
        png: &[u8],
        path: &Path,
    ) -> Result<RgbImage> {
        let img = decode_png(png).map_err(|e| {
            DataError::invalid(
                path,
                format!("image feature '{name}', frame {frame}: not a readable PNG ({e})"),
            )
        })?;
        let size = self
            .spec
            .feature(name)
            .and_then(|f| f.image)
            .expect("an image feature");
        if (img.width, img.height) != (size.width, size.height) {
            return Err(DataError::invalid(
                path,
                format!(
                    "image feature '{name}', frame {frame}: the PNG is {}×{}, info.json declares {size} (width×height)",
                    img.width, img.height
                ),
            ));
        }
        Ok(img)
    }

    /// Stats from `meta/stats.json` (computed from the data when the file is absent).
    pub fn stats(&self) -> &DatasetStats {
        &self.stats
    }

    /// Recomputes stats of every vector feature and the timestamp from the loaded frames
    /// (image features, which are not held in memory, are left out).
    pub fn compute_stats(&self) -> DatasetStats {
        let mut out = DatasetStats::default();
        let (mut fi, mut ii) = (0, 0);
        for f in &self.spec.features {
            let s = match f.dtype {
                Dtype::Float32 => {
                    fi += 1;
                    FeatureStats::from_f32(&self.f32_cols[fi - 1], f.dim)
                }
                Dtype::Int64 => {
                    ii += 1;
                    FeatureStats::from_i64(&self.i64_cols[ii - 1], f.dim)
                }
                Dtype::Image => continue,
            };
            out.features.insert(f.name.clone(), s);
        }
        out.features.insert(
            TIMESTAMP.into(),
            FeatureStats::from_f32(&self.timestamps, 1),
        );
        out
    }

    /// A copy of episode `index` as a buffer, e.g. to write a filtered or merged dataset.
    ///
    /// Images are read from disk and decoded (each is checked, and their statistics are
    /// recomputed from the pixels); the buffer keeps the stored PNG files unchanged.
    pub fn episode_buffer(&self, index: usize) -> Result<EpisodeBuffer> {
        let ep = self.episodes.get(index).ok_or_else(|| {
            DataError::Argument(format!(
                "episode {index} out of range ({})",
                self.episodes.len()
            ))
        })?;
        let task = ep.tasks.first().cloned().unwrap_or_else(|| {
            self.tasks
                .get(self.task_index[ep.start] as usize)
                .cloned()
                .unwrap_or_default()
        });
        let mut buf = EpisodeBuffer::with_capacity(&self.spec, task, ep.len());
        let mut fi = 0;
        let mut ii = 0;
        let mut gi = 0;
        for f in &self.spec.features {
            let range = ep.start * f.dim..ep.end * f.dim;
            match f.dtype {
                Dtype::Float32 => {
                    buf.f32_cols[fi].extend_from_slice(&self.f32_cols[fi][range]);
                    fi += 1;
                }
                Dtype::Int64 => {
                    buf.i64_cols[ii].extend_from_slice(&self.i64_cols[ii][range]);
                    ii += 1;
                }
                Dtype::Image => {
                    let mut col = ImageColumn::default();
                    self.for_each_png(&f.name, ep.frames(), |frame, png, path| {
                        let img = self.decode_checked(&f.name, frame, png, path)?;
                        col.push_png(png, &img.rgb);
                        Ok(())
                    })?;
                    buf.images[gi] = col;
                    gi += 1;
                }
            }
        }
        buf.len = ep.len();
        for s in self.segments.iter().filter(|s| s.episode == index) {
            buf.segments.push(SegmentRun {
                start: s.start - ep.start,
                label: s.label,
            });
        }
        Ok(buf)
    }
}

/// Checks `index`, `episode_index` and `frame_index` row by row against the episodes table.
struct RowChecker<'a> {
    rows: &'a [EpisodeRow],
    pos: usize,
    ep: usize,
}

impl RowChecker<'_> {
    fn check(&mut self, idx: &[i64], ep: &[i64], fr: &[i64], path: &Path) -> Result<()> {
        for i in 0..idx.len() {
            while self.ep < self.rows.len() && self.pos >= self.rows[self.ep].info.end {
                self.ep += 1;
            }
            let Some(row) = self.rows.get(self.ep) else {
                return Err(DataError::invalid(
                    path,
                    format!("has more rows than the {} frames listed", self.pos),
                ));
            };
            let want = (
                self.pos as i64,
                row.info.index as i64,
                (self.pos - row.info.start) as i64,
            );
            let got = (idx[i], ep[i], fr[i]);
            if got != want {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "row {} has (index, episode_index, frame_index) = {got:?}, expected {want:?} from meta/episodes",
                        self.pos
                    ),
                ));
            }
            self.pos += 1;
        }
        Ok(())
    }
}

fn build_segments(
    episodes: &[EpisodeInfo],
    seg_index: &[i64],
    seg_label: &[i64],
    num_labels: usize,
) -> std::result::Result<Vec<Segment>, String> {
    let mut out: Vec<Segment> = Vec::new();
    for ep in episodes {
        for frame in ep.frames() {
            let (id, label) = (seg_index[frame], seg_label[frame]);
            if label < 0 || label as usize >= num_labels {
                return Err(format!(
                    "frame {frame} has segment_label {label}, but there are {num_labels} labels"
                ));
            }
            match out.last_mut() {
                Some(s) if s.episode == ep.index && s.index as i64 == id => {
                    if s.label as i64 != label {
                        return Err(format!("segment {id} changes label at frame {frame}"));
                    }
                    s.end = frame + 1;
                }
                last => {
                    if id < 0 || last.is_some_and(|s| id <= s.index as i64) {
                        return Err(format!(
                            "segment_index {id} at frame {frame} is not increasing"
                        ));
                    }
                    out.push(Segment {
                        index: id as usize,
                        episode: ep.index,
                        label: label as usize,
                        start: frame,
                        end: frame + 1,
                    });
                }
            }
        }
    }
    Ok(out)
}

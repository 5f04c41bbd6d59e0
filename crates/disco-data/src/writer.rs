//! Writing a dataset in LeRobot v3.0 layout, atomically.
//!
//! Everything is written into a hidden sibling directory (`.<name>.tmp-<pid>-<n>`) that is
//! renamed onto the target only after the last metadata file is complete, so an interrupted or
//! failed write never leaves a half-written dataset at the target path. A writer dropped
//! without [`DatasetWriter::finish`] (an error, a panic) deletes its temporary directory; one
//! whose process was killed cannot, and the next writer of the same target removes it (a
//! sibling whose pid is no longer a running process).
//!
//! Episodes are streamed to `data/chunk-CCC/file-FFF.parquet` as they are added, one parquet row
//! group per episode (as LeRobot does), and a new file is started once the current one would
//! grow past `data_files_size_in_mb` (estimated from the bytes written so far plus the next
//! episode's in-memory size; the parquet footer is not counted, so files can exceed it slightly). The metadata (`meta/episodes/...`, `meta/tasks.parquet`,
//! `meta/stats.json`, `meta/info.json`) is written at `finish`.
//!
//! Image columns hold PNG files, which are already compressed: their `bytes` leaf is written
//! without parquet compression, dictionary or statistics (min/max of PNG blobs would only bloat
//! the footer).

use std::collections::HashMap;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;

use arrow_array::ArrayRef;
use arrow_array::RecordBatch;
use arrow_schema::{Field, Schema, SchemaRef};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::properties::{EnabledStatistics, WriterProperties};
use parquet::schema::types::ColumnPath;

use crate::columns::{
    f32_column, f64_list_column, f64_nested_list_column, field, i64_column, i64_list_column,
    image_column, string_list_column,
};
use crate::episode::EpisodeBuffer;
use crate::error::{DataError, Result};
use crate::info::{format_path, Info, EPISODES_PATH, INFO_PATH, STATS_PATH, TASKS_PATH};
use crate::spec::{
    DatasetSpec, Dtype, EPISODE_INDEX, FRAME_INDEX, INDEX, SEGMENT_INDEX, SEGMENT_LABEL,
    TASK_INDEX, TIMESTAMP,
};
use crate::stats::{DatasetStats, FeatureStats};
use crate::tasks::write_tasks;

/// How [`DatasetWriter::create_with`] treats an existing target.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct WriteOptions {
    /// Replace a dataset already at the target path. A file, or a non-empty directory that is
    /// not a dataset (no `meta/info.json`), is never replaced.
    pub overwrite: bool,
}

/// What [`DatasetWriter::finish`] wrote.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct DatasetSummary {
    pub path: PathBuf,
    pub total_episodes: usize,
    pub total_frames: usize,
    pub total_tasks: usize,
    pub total_segments: usize,
    /// Data files, relative to `path`, in order.
    pub data_files: Vec<PathBuf>,
}

struct DataFile {
    writer: ArrowWriter<File>,
    chunk: usize,
    file: usize,
    path: PathBuf,
    episodes: usize,
}

struct EpisodeRecord {
    length: usize,
    task: String,
    from: usize,
    chunk: usize,
    file: usize,
    /// Per-episode stats of every numeric column, in `columns` order.
    stats: Vec<FeatureStats>,
}

/// A dataset being written. See the module docs for the on-disk protocol.
pub struct DatasetWriter {
    dir: PathBuf,
    tmp: PathBuf,
    spec: DatasetSpec,
    options: WriteOptions,
    schema: SchemaRef,
    /// Names of all columns, in schema order.
    columns: Vec<String>,
    tasks: Vec<String>,
    task_lookup: HashMap<String, usize>,
    episodes: Vec<EpisodeRecord>,
    current: Option<DataFile>,
    next_file: (usize, usize),
    data_files: Vec<PathBuf>,
    total_frames: usize,
    total_segments: usize,
    file_limit_bytes: u64,
    /// Set when a write failed part-way: the data files can no longer be trusted.
    poisoned: Option<String>,
    finished: bool,
    #[cfg(test)]
    pub(crate) fail_before_rename: bool,
}

static TMP_COUNTER: AtomicU64 = AtomicU64::new(0);

fn sibling(dir: &Path, kind: &str) -> PathBuf {
    let name = dir
        .file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_else(|| "dataset".into());
    let n = TMP_COUNTER.fetch_add(1, Ordering::Relaxed);
    dir.with_file_name(format!(".{name}.{kind}-{}-{n}", std::process::id()))
}

/// The pid and counter of a [`sibling`] name of `dir` of this `kind`
/// (`.<name>.<kind>-<pid>-<n>`), if `entry` is one.
fn sibling_owner(dir_name: &str, kind: &str, entry: &str) -> Option<(u32, u64)> {
    let rest = entry.strip_prefix(&format!(".{dir_name}.{kind}-"))?;
    let (pid, n) = rest.split_once('-')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    if !digits(pid) || !digits(n) {
        return None;
    }
    Some((pid.parse().ok()?, n.parse().ok()?))
}

/// Whether process `pid` may still be running. Without `/proc` nothing can be told, and every
/// process counts as running (its files are kept).
fn process_may_be_alive(pid: u32) -> bool {
    let proc = Path::new("/proc");
    !proc.join("self").exists() || proc.join(pid.to_string()).exists()
}

/// Removes the temporary and replaced siblings of `dir` (`.<name>.tmp-<pid>-<n>`,
/// `.<name>.old-<pid>-<n>`) left by a writer of the same target whose process is gone (killed
/// before it could clean up). Those of a running process, this one included, are kept: they
/// may be another writer's work in progress. Returns what was removed.
fn remove_stale_siblings(dir: &Path) -> Vec<PathBuf> {
    let (Some(name), Some(parent)) = (dir.file_name(), dir.parent()) else {
        return Vec::new();
    };
    let name = name.to_string_lossy();
    let parent = if parent.as_os_str().is_empty() {
        Path::new(".")
    } else {
        parent
    };
    let Ok(entries) = std::fs::read_dir(parent) else {
        return Vec::new();
    };
    let mut removed = Vec::new();
    for entry in entries.flatten() {
        let entry_name = entry.file_name();
        let entry_name = entry_name.to_string_lossy();
        let stale = ["tmp", "old"].into_iter().any(|kind| {
            sibling_owner(&name, kind, &entry_name)
                .is_some_and(|(pid, _)| pid != std::process::id() && !process_may_be_alive(pid))
        });
        let path = entry.path();
        let is_dir = std::fs::symlink_metadata(&path).is_ok_and(|m| m.is_dir());
        if stale && is_dir && std::fs::remove_dir_all(&path).is_ok() {
            removed.push(path);
        }
    }
    removed
}

/// What is at the target path now.
enum Target {
    Absent,
    EmptyDir,
    Dataset,
}

fn inspect_target(dir: &Path, options: WriteOptions) -> Result<Target> {
    let meta = match std::fs::symlink_metadata(dir) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Target::Absent),
        Err(e) => return Err(DataError::io(dir, e)),
    };
    if !meta.is_dir() {
        if options.overwrite {
            return Err(DataError::NotADataset {
                path: dir.to_path_buf(),
                what: "a file, not a directory".into(),
            });
        }
        return Err(DataError::AlreadyExists {
            path: dir.to_path_buf(),
            message: "exists and is not a directory".into(),
        });
    }
    if dir.join(INFO_PATH).exists() {
        return if options.overwrite {
            Ok(Target::Dataset)
        } else {
            Err(DataError::AlreadyExists {
                path: dir.to_path_buf(),
                message:
                    "already holds a dataset (meta/info.json); ask for overwrite to replace it"
                        .into(),
            })
        };
    }
    let mut entries = std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))?;
    if entries.next().is_some() {
        if options.overwrite {
            return Err(DataError::NotADataset {
                path: dir.to_path_buf(),
                what: "a non-empty directory without meta/info.json".into(),
            });
        }
        return Err(DataError::AlreadyExists {
            path: dir.to_path_buf(),
            message:
                "is a non-empty directory without meta/info.json; not writing a dataset over it"
                    .into(),
        });
    }
    Ok(Target::EmptyDir)
}

impl DatasetWriter {
    /// Starts a dataset at `dir`; fails if `dir` already holds anything.
    pub fn create(dir: impl AsRef<Path>, spec: DatasetSpec) -> Result<Self> {
        Self::create_with(dir, spec, WriteOptions::default())
    }

    /// Starts a dataset at `dir`.
    ///
    /// Everything that can be checked up front is: the spec, the target (an existing dataset
    /// without `overwrite`, a file, or a non-empty foreign directory is an error; with
    /// `overwrite`, only a dataset or an empty directory is replaced, anything else is
    /// [`DataError::NotADataset`]), and that the parent directory is writable (the temporary
    /// directory is created here). Temporary directories that an earlier writer of the same
    /// target left behind when its process was killed are removed here.
    pub fn create_with(
        dir: impl AsRef<Path>,
        spec: DatasetSpec,
        options: WriteOptions,
    ) -> Result<Self> {
        let dir = dir.as_ref().to_path_buf();
        spec.validate()?;
        if dir.file_name().is_none() {
            return Err(DataError::invalid(
                &dir,
                "a dataset path must end in a directory name",
            ));
        }
        inspect_target(&dir, options)?;
        if let Some(parent) = dir.parent().filter(|p| !p.as_os_str().is_empty()) {
            std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
        remove_stale_siblings(&dir);
        let tmp = sibling(&dir, "tmp");
        std::fs::create_dir(&tmp).map_err(|e| DataError::io(&tmp, e))?;
        for sub in ["data", "meta"] {
            let p = tmp.join(sub);
            if let Err(e) = std::fs::create_dir(&p) {
                let _ = std::fs::remove_dir_all(&tmp);
                return Err(DataError::io(&p, e));
            }
        }

        let mut fields = Vec::new();
        let mut columns = Vec::new();
        for f in &spec.features {
            fields.push(field(&f.name, f.dtype, f.dim));
            columns.push(f.name.clone());
        }
        fields.push(field(TIMESTAMP, Dtype::Float32, 1));
        columns.push(TIMESTAMP.into());
        let mut ints = vec![FRAME_INDEX, EPISODE_INDEX, INDEX, TASK_INDEX];
        if spec.segment_labels.is_some() {
            ints.extend([SEGMENT_INDEX, SEGMENT_LABEL]);
        }
        for name in ints {
            fields.push(field(name, Dtype::Int64, 1));
            columns.push(name.into());
        }
        let schema: SchemaRef = Arc::new(Schema::new(fields.into_iter().collect::<Vec<Field>>()));
        let file_limit_bytes = spec.data_files_size_in_mb * 1024 * 1024;
        Ok(DatasetWriter {
            dir,
            tmp,
            spec,
            options,
            schema,
            columns,
            tasks: Vec::new(),
            task_lookup: HashMap::new(),
            episodes: Vec::new(),
            current: None,
            next_file: (0, 0),
            data_files: Vec::new(),
            total_frames: 0,
            total_segments: 0,
            file_limit_bytes,
            poisoned: None,
            finished: false,
            #[cfg(test)]
            fail_before_rename: false,
        })
    }

    /// The spec episodes must match.
    pub fn spec(&self) -> &DatasetSpec {
        &self.spec
    }

    /// An empty episode buffer for this dataset.
    pub fn new_episode(&self, task: impl Into<String>) -> EpisodeBuffer {
        EpisodeBuffer::new(&self.spec, task)
    }

    /// Number of episodes added so far.
    pub fn num_episodes(&self) -> usize {
        self.episodes.len()
    }

    /// Appends an episode and returns its `episode_index`.
    ///
    /// An episode that does not fit the spec is rejected without touching the dataset; an I/O
    /// failure while writing poisons the writer (later calls and `finish` fail, and nothing
    /// is left at the target).
    pub fn add_episode(&mut self, episode: &EpisodeBuffer) -> Result<usize> {
        if let Some(why) = &self.poisoned {
            return Err(DataError::invalid(
                &self.tmp,
                format!("an earlier write failed ({why})"),
            ));
        }
        if episode.spec.features != self.spec.features
            || episode.spec.segment_labels != self.spec.segment_labels
        {
            return Err(DataError::Episode(
                "the episode buffer was made for a different spec".into(),
            ));
        }
        if episode.is_empty() {
            return Err(DataError::Episode(
                "an episode needs at least one frame".into(),
            ));
        }
        let index = self.episodes.len();
        let task_index = self
            .task_lookup
            .get(episode.task())
            .copied()
            .unwrap_or(self.tasks.len());
        let (batch, stats, segments) = self.episode_batch(episode, index, task_index)?;

        if let Err(e) = self.write_batch(&batch) {
            self.poisoned = Some(e.to_string());
            return Err(e);
        }
        let cur = self.current.as_ref().expect("write_batch opens a file");
        self.episodes.push(EpisodeRecord {
            length: episode.len(),
            task: episode.task().to_string(),
            from: self.total_frames,
            chunk: cur.chunk,
            file: cur.file,
            stats,
        });
        if task_index == self.tasks.len() {
            self.tasks.push(episode.task().to_string());
            self.task_lookup
                .insert(episode.task().to_string(), task_index);
        }
        self.total_frames += episode.len();
        self.total_segments += segments;
        Ok(index)
    }

    /// The record batch of one episode, its per-column stats and its number of segments.
    fn episode_batch(
        &self,
        ep: &EpisodeBuffer,
        episode_index: usize,
        task_index: usize,
    ) -> Result<(RecordBatch, Vec<FeatureStats>, usize)> {
        let n = ep.len();
        let from = self.total_frames;
        let mut arrays: Vec<ArrayRef> = Vec::with_capacity(self.columns.len());
        let mut stats = Vec::with_capacity(self.columns.len());
        let (mut fi, mut ii, mut gi) = (0, 0, 0);
        for f in &self.spec.features {
            match f.dtype {
                Dtype::Float32 => {
                    let v = &ep.f32_cols[fi];
                    fi += 1;
                    stats.push(FeatureStats::from_f32(v, f.dim));
                    arrays.push(f32_column(v.clone(), f.dim));
                }
                Dtype::Int64 => {
                    let v = &ep.i64_cols[ii];
                    ii += 1;
                    stats.push(FeatureStats::from_i64(v, f.dim));
                    arrays.push(i64_column(v.clone(), f.dim));
                }
                Dtype::Image => {
                    let col = &ep.images[gi];
                    gi += 1;
                    if col.bytes.len() > i32::MAX as usize {
                        return Err(DataError::Episode(format!(
                            "image feature '{}' holds {} bytes in one episode (at most 2 GiB)",
                            f.name,
                            col.bytes.len()
                        )));
                    }
                    stats.push(col.sums.to_stats());
                    arrays.push(image_column(col));
                }
            }
        }
        let fps = f64::from(self.spec.fps);
        let timestamps: Vec<f32> = (0..n).map(|t| (t as f64 / fps) as f32).collect();
        stats.push(FeatureStats::from_f32(&timestamps, 1));
        arrays.push(f32_column(timestamps, 1));
        let mut int_cols: Vec<Vec<i64>> = vec![
            (0..n as i64).collect(),
            vec![episode_index as i64; n],
            (from as i64..(from + n) as i64).collect(),
            vec![task_index as i64; n],
        ];
        let mut segments = 0;
        if self.spec.segment_labels.is_some() {
            let mut seg_index = vec![0i64; n];
            let mut seg_label = vec![0i64; n];
            for (label, range) in ep.segments() {
                let id = (self.total_segments + segments) as i64;
                seg_index[range.clone()].fill(id);
                seg_label[range].fill(label as i64);
                segments += 1;
            }
            int_cols.push(seg_index);
            int_cols.push(seg_label);
        }
        for v in int_cols {
            stats.push(FeatureStats::from_i64(&v, 1));
            arrays.push(i64_column(v, 1));
        }
        let batch = RecordBatch::try_new(self.schema.clone(), arrays)
            .map_err(|e| DataError::arrow(&self.tmp, e))?;
        Ok((batch, stats, segments))
    }

    fn open_next_file(&mut self) -> Result<()> {
        let (chunk, file) = self.next_file;
        let rel = format_path(
            crate::info::DEFAULT_DATA_PATH,
            &[("chunk_index", chunk), ("file_index", file)],
        )
        .expect("the default template is valid");
        let path = self.tmp.join(&rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
        let f = File::create(&path).map_err(|e| DataError::io(&path, e))?;
        let mut props = WriterProperties::builder().set_compression(Compression::SNAPPY);
        for image in self.spec.features_of(Dtype::Image) {
            let bytes = ColumnPath::new(vec![image.name.clone(), "bytes".into()]);
            props = props
                .set_column_compression(bytes.clone(), Compression::UNCOMPRESSED)
                .set_column_dictionary_enabled(bytes.clone(), false)
                .set_column_statistics_enabled(bytes, EnabledStatistics::None);
        }
        let writer = ArrowWriter::try_new(f, self.schema.clone(), Some(props.build()))
            .map_err(|e| DataError::parquet(&path, e))?;
        self.current = Some(DataFile {
            writer,
            chunk,
            file,
            path,
            episodes: 0,
        });
        self.data_files.push(PathBuf::from(rel));
        self.next_file = if file + 1 >= self.spec.chunks_size {
            (chunk + 1, 0)
        } else {
            (chunk, file + 1)
        };
        Ok(())
    }

    fn close_current(&mut self) -> Result<()> {
        if let Some(cur) = self.current.take() {
            cur.writer
                .close()
                .map_err(|e| DataError::parquet(&cur.path, e))?;
        }
        Ok(())
    }

    fn write_batch(&mut self, batch: &RecordBatch) -> Result<()> {
        let estimate = batch.get_array_memory_size() as u64;
        let full = self.current.as_ref().is_some_and(|c| {
            c.episodes > 0 && c.writer.bytes_written() as u64 + estimate > self.file_limit_bytes
        });
        if full {
            self.close_current()?;
        }
        if self.current.is_none() {
            self.open_next_file()?;
        }
        let cur = self.current.as_mut().expect("opened above");
        cur.writer
            .write(batch)
            .map_err(|e| DataError::parquet(&cur.path, e))?;
        // One row group per episode, so a reader can fetch an episode by row group.
        cur.writer
            .flush()
            .map_err(|e| DataError::parquet(&cur.path, e))?;
        cur.episodes += 1;
        Ok(())
    }

    fn write_episodes_table(&self) -> Result<()> {
        let rel = format_path(EPISODES_PATH, &[("chunk_index", 0), ("file_index", 0)])
            .expect("valid template");
        let path = self.tmp.join(rel);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| DataError::io(parent, e))?;
        }
        let eps = &self.episodes;
        let ints = |f: &dyn Fn(usize, &EpisodeRecord) -> usize| -> ArrayRef {
            i64_column(
                eps.iter()
                    .enumerate()
                    .map(|(i, e)| f(i, e) as i64)
                    .collect(),
                1,
            )
        };
        let mut fields = Vec::new();
        let mut arrays: Vec<ArrayRef> = Vec::new();
        let mut push = |name: String, a: ArrayRef| {
            fields.push(Field::new(name, a.data_type().clone(), true));
            arrays.push(a);
        };
        push(EPISODE_INDEX.into(), ints(&|i, _| i));
        push(
            "tasks".into(),
            string_list_column(&eps.iter().map(|e| vec![e.task.clone()]).collect::<Vec<_>>()),
        );
        push("length".into(), ints(&|_, e| e.length));
        push("data/chunk_index".into(), ints(&|_, e| e.chunk));
        push("data/file_index".into(), ints(&|_, e| e.file));
        push("dataset_from_index".into(), ints(&|_, e| e.from));
        push("dataset_to_index".into(), ints(&|_, e| e.from + e.length));
        for (c, name) in self.columns.iter().enumerate() {
            type Pick = fn(&FeatureStats) -> &[f64];
            let picks: [(&str, Pick); 4] = [
                ("min", |s| &s.min),
                ("max", |s| &s.max),
                ("mean", |s| &s.mean),
                ("std", |s| &s.std),
            ];
            for (stat, pick) in picks {
                let rows: Vec<&[f64]> = eps.iter().map(|e| pick(&e.stats[c])).collect();
                let shape = &eps[0].stats[c].shape;
                let column = if shape.len() > 1 {
                    f64_nested_list_column(&rows, shape)
                } else {
                    f64_list_column(&rows)
                };
                push(format!("stats/{name}/{stat}"), column);
            }
            let counts: Vec<[i64; 1]> = eps.iter().map(|e| [e.stats[c].count as i64]).collect();
            let rows: Vec<&[i64]> = counts.iter().map(|c| c.as_slice()).collect();
            push(format!("stats/{name}/count"), i64_list_column(&rows));
        }
        push("meta/episodes/chunk_index".into(), ints(&|_, _| 0));
        push("meta/episodes/file_index".into(), ints(&|_, _| 0));
        let schema = Arc::new(Schema::new(fields));
        let batch =
            RecordBatch::try_new(schema.clone(), arrays).map_err(|e| DataError::arrow(&path, e))?;
        let file = File::create(&path).map_err(|e| DataError::io(&path, e))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::SNAPPY)
            .build();
        let mut w = ArrowWriter::try_new(file, schema, Some(props))
            .map_err(|e| DataError::parquet(&path, e))?;
        w.write(&batch).map_err(|e| DataError::parquet(&path, e))?;
        w.close().map_err(|e| DataError::parquet(&path, e))?;
        Ok(())
    }

    fn dataset_stats(&self) -> DatasetStats {
        let mut out = DatasetStats::default();
        for (c, name) in self.columns.iter().enumerate() {
            if let Some(s) = FeatureStats::merge(self.episodes.iter().map(|e| &e.stats[c])) {
                out.features.insert(name.clone(), s);
            }
        }
        out
    }

    fn write_all_meta(&mut self) -> Result<()> {
        if let Some(why) = &self.poisoned {
            return Err(DataError::invalid(
                &self.tmp,
                format!("an earlier write failed ({why})"),
            ));
        }
        if self.episodes.is_empty() {
            return Err(DataError::invalid(
                &self.dir,
                "no episodes were added; not writing an empty dataset",
            ));
        }
        self.close_current()?;
        self.write_episodes_table()?;
        write_tasks(&self.tmp.join(TASKS_PATH), &self.tasks)?;
        self.dataset_stats().write(&self.tmp.join(STATS_PATH))?;
        // info.json last: its presence marks a complete dataset.
        Info::from_spec(
            &self.spec,
            self.episodes.len(),
            self.total_frames,
            self.tasks.len(),
        )
        .write(&self.tmp.join(INFO_PATH))?;
        #[cfg(test)]
        if self.fail_before_rename {
            return Err(DataError::invalid(
                &self.tmp,
                "injected failure before rename",
            ));
        }
        Ok(())
    }

    /// Moves the finished temporary directory onto the target.
    fn publish(&self) -> Result<()> {
        match inspect_target(&self.dir, self.options)? {
            Target::Absent => {
                std::fs::rename(&self.tmp, &self.dir).map_err(|e| DataError::io(&self.dir, e))
            }
            Target::EmptyDir => {
                std::fs::remove_dir(&self.dir).map_err(|e| DataError::io(&self.dir, e))?;
                std::fs::rename(&self.tmp, &self.dir).map_err(|e| DataError::io(&self.dir, e))
            }
            Target::Dataset => {
                let old = sibling(&self.dir, "old");
                std::fs::rename(&self.dir, &old).map_err(|e| DataError::io(&self.dir, e))?;
                if let Err(e) = std::fs::rename(&self.tmp, &self.dir) {
                    let _ = std::fs::rename(&old, &self.dir);
                    return Err(DataError::io(&self.dir, e));
                }
                // The new dataset is in place; a leftover hidden `.old` sibling is harmless.
                let _ = std::fs::remove_dir_all(&old);
                Ok(())
            }
        }
    }

    /// Writes the metadata and moves the dataset into place.
    ///
    /// On error nothing is left at the target (an overwritten dataset stays as it was) and
    /// the temporary directory is removed.
    pub fn finish(mut self) -> Result<DatasetSummary> {
        self.write_all_meta()?;
        self.publish()?;
        self.finished = true;
        Ok(DatasetSummary {
            path: self.dir.clone(),
            total_episodes: self.episodes.len(),
            total_frames: self.total_frames,
            total_tasks: self.tasks.len(),
            total_segments: self.total_segments,
            data_files: std::mem::take(&mut self.data_files),
        })
    }
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        if !self.finished {
            drop(self.current.take());
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::spec::FeatureSpec;

    fn spec() -> DatasetSpec {
        DatasetSpec::new(30).with_feature(FeatureSpec::float32("x", 2))
    }

    fn episode(spec: &DatasetSpec, n: usize) -> EpisodeBuffer {
        let mut b = EpisodeBuffer::new(spec, "t");
        for i in 0..n {
            b.push_frame(&[&[i as f32, 1.0]]).unwrap();
        }
        b
    }

    fn entries(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn injected_failure_leaves_nothing_behind() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("ds");
        let mut w = DatasetWriter::create(&target, spec()).unwrap();
        w.add_episode(&episode(&spec(), 5)).unwrap();
        w.fail_before_rename = true;
        let err = w.finish().unwrap_err();
        assert!(err.to_string().contains("injected"), "{err}");
        assert!(
            entries(root.path()).is_empty(),
            "left behind: {:?}",
            entries(root.path())
        );
    }

    #[test]
    fn failed_overwrite_keeps_the_old_dataset() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("ds");
        let mut w = DatasetWriter::create(&target, spec()).unwrap();
        w.add_episode(&episode(&spec(), 3)).unwrap();
        w.finish().unwrap();
        let before = std::fs::read(target.join(INFO_PATH)).unwrap();

        let opts = WriteOptions { overwrite: true };
        let mut w = DatasetWriter::create_with(&target, spec(), opts).unwrap();
        w.add_episode(&episode(&spec(), 7)).unwrap();
        w.fail_before_rename = true;
        assert!(w.finish().is_err());
        assert_eq!(std::fs::read(target.join(INFO_PATH)).unwrap(), before);
        assert_eq!(entries(root.path()), vec!["ds".to_string()]);
    }

    #[test]
    fn a_killed_writers_temporaries_are_removed_by_the_next() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("ds");
        // pid_max is at most 2^22 on Linux: this process cannot be running.
        let dead = 999_999_999u32;
        let stale = [
            root.path().join(format!(".ds.tmp-{dead}-0")),
            root.path().join(format!(".ds.old-{dead}-3")),
        ];
        let kept = [
            // This process's own (another writer of it may be at work).
            root.path()
                .join(format!(".ds.tmp-{}-77", std::process::id())),
            // Another target's, and names that only look alike.
            root.path().join(format!(".other.tmp-{dead}-0")),
            root.path().join(format!(".ds.tmp-{dead}-x")),
            root.path().join(format!(".ds.tmp-{dead}")),
        ];
        for d in stale.iter().chain(&kept) {
            std::fs::create_dir_all(d.join("data")).unwrap();
            std::fs::write(d.join("data/file-000.parquet"), b"partial").unwrap();
        }
        // A file of the same shape is not a writer's (which makes directories).
        let file = root.path().join(format!(".ds.tmp-{dead}-9"));
        std::fs::write(&file, b"").unwrap();
        let mut w = DatasetWriter::create(&target, spec()).unwrap();
        for d in &stale {
            assert!(!d.exists(), "{} left behind", d.display());
        }
        for d in &kept {
            assert!(d.exists(), "{} removed", d.display());
        }
        assert!(file.exists());
        w.add_episode(&episode(&spec(), 2)).unwrap();
        w.finish().unwrap();
        assert!(target.join(INFO_PATH).exists());
    }

    #[test]
    fn only_a_dataset_or_an_empty_directory_is_overwritten() {
        let root = tempfile::tempdir().unwrap();
        let opts = WriteOptions { overwrite: true };
        let write = |dir: &Path| -> Result<DatasetSummary> {
            let mut w = DatasetWriter::create_with(dir, spec(), opts)?;
            w.add_episode(&episode(&spec(), 2))?;
            w.finish()
        };
        let empty = root.path().join("empty");
        std::fs::create_dir(&empty).unwrap();
        write(&empty).unwrap();
        write(&empty).unwrap();
        let foreign = root.path().join("run");
        std::fs::create_dir_all(foreign.join("checkpoints")).unwrap();
        let file = root.path().join("file");
        std::fs::write(&file, b"keep").unwrap();
        for dir in [&foreign, &file] {
            let e = write(dir).unwrap_err();
            assert!(matches!(e, DataError::NotADataset { .. }), "{e:?}");
            let msg = e.to_string();
            assert!(
                msg.starts_with(&format!(
                    "{} is not a dataset: refusing to overwrite it",
                    dir.display()
                )) && !msg.contains('\n'),
                "{msg}"
            );
        }
        assert!(foreign.join("checkpoints").is_dir());
        assert_eq!(std::fs::read(&file).unwrap(), b"keep");
        // Without overwrite, the messages are the ones they were.
        let e = DatasetWriter::create(&foreign, spec()).err().unwrap();
        assert!(e.to_string().contains("non-empty directory"), "{e}");
    }

    #[test]
    fn dropped_writer_removes_its_temporary_dir() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("ds");
        let mut w = DatasetWriter::create(&target, spec()).unwrap();
        w.add_episode(&episode(&spec(), 2)).unwrap();
        assert_eq!(
            entries(root.path()).len(),
            1,
            "the temporary dir exists while writing"
        );
        drop(w);
        assert!(entries(root.path()).is_empty());
    }

    #[test]
    fn small_file_limit_rolls_data_files() {
        let root = tempfile::tempdir().unwrap();
        let target = root.path().join("ds");
        let mut spec = spec();
        spec.chunks_size = 2;
        let mut w = DatasetWriter::create(&target, spec.clone()).unwrap();
        w.file_limit_bytes = 2_000; // smaller than one episode: one file per episode
        for _ in 0..3 {
            w.add_episode(&episode(&spec, 200)).unwrap();
        }
        let summary = w.finish().unwrap();
        let names: Vec<&str> = summary
            .data_files
            .iter()
            .map(|p| p.to_str().unwrap())
            .collect();
        assert_eq!(
            names,
            [
                "data/chunk-000/file-000.parquet",
                "data/chunk-000/file-001.parquet",
                "data/chunk-001/file-000.parquet"
            ]
        );
        let ds = crate::Dataset::open(&target).unwrap();
        assert_eq!(ds.num_frames(), 600);
        assert_eq!(ds.f32_feature("x").unwrap().row(599), &[199.0, 1.0]);
        assert_eq!(ds.episodes()[2].start, 400);
    }
}

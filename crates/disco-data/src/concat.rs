//! One dataset from several of the same layout, episode after episode: the union of teacher
//! datasets a merged (multitask) student trains on.

use std::path::Path;

use crate::error::{DataError, Result};
use crate::reader::Dataset;
use crate::spec::DatasetSpec;
use crate::writer::{DatasetSummary, DatasetWriter, WriteOptions};

/// The layout a frame has: fps, features (name, dtype, width) and behaviour labels, written
/// out for error messages.
pub fn describe_layout(spec: &DatasetSpec) -> String {
    let features: Vec<String> = spec
        .features
        .iter()
        .map(|f| match f.image {
            Some(size) => format!("{} image {size}", f.name),
            None => format!("{} {}×{}", f.name, f.dtype.as_str(), f.dim),
        })
        .collect();
    let labels = spec
        .segment_labels
        .as_ref()
        .map_or("no segment labels".to_string(), |l| {
            format!("{} segment labels", l.len())
        });
    format!("{} fps, [{}], {labels}", spec.fps, features.join(", "))
}

/// Whether frames of `a` and `b` mean the same: equal fps, features and labels (file-size
/// settings may differ).
fn same_layout(a: &DatasetSpec, b: &DatasetSpec) -> bool {
    a.fps == b.fps && a.features == b.features && a.segment_labels == b.segment_labels
}

/// Writes the episodes of `sources`, in order, as one dataset at `dir` (as
/// [`DatasetWriter::create_with`] with `options`: nothing is left half written). Fails before
/// writing if the sources are not all of one layout, naming the first that differs and both
/// layouts.
pub fn concat(sources: &[&Dataset], dir: &Path, options: WriteOptions) -> Result<DatasetSummary> {
    let first = sources
        .first()
        .ok_or_else(|| DataError::invalid(dir, "nothing to concatenate"))?;
    for other in &sources[1..] {
        if !same_layout(first.spec(), other.spec()) {
            return Err(DataError::invalid(
                other.root(),
                format!(
                    "layout {} differs from {}'s {}",
                    describe_layout(other.spec()),
                    first.root().display(),
                    describe_layout(first.spec())
                ),
            ));
        }
    }
    let mut writer = DatasetWriter::create_with(dir, first.spec().clone(), options)?;
    for source in sources {
        for e in 0..source.num_episodes() {
            writer.add_episode(&source.episode_buffer(e)?)?;
        }
    }
    writer.finish()
}

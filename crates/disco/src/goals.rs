//! Goal examples as their readers take them: the set, and the dataset its frames are in.
//! DynaGuide's targets, the goal-conditioned student's goals and the guidance checks all read
//! them here, so none of them depends on another for it.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use disco_data::{Dataset, GoalExamples, GOAL_EXAMPLES_FILE};

/// Loads a goal-example set and the dataset its frame indices refer to.
///
/// `path` is a play dataset directory (its `goal_examples.json`) or a `goal_examples.json`
/// file; for a file the dataset is the one the set names, or else the file's directory (so a
/// dataset that was moved together with its examples still works). The set is checked against
/// the dataset, so stale frame indices fail here rather than produce wrong targets.
pub fn load_goal_examples(path: &Path) -> Result<(GoalExamples, Dataset, PathBuf)> {
    let (file, root) = if path.is_dir() {
        (path.join(GOAL_EXAMPLES_FILE), Some(path.to_path_buf()))
    } else {
        (path.to_path_buf(), None)
    };
    let examples = GoalExamples::load(&file)?;
    let root = root.unwrap_or_else(|| {
        if examples.dataset.is_dir() {
            examples.dataset.clone()
        } else {
            match file.parent() {
                Some(dir) if !dir.as_os_str().is_empty() => dir.to_path_buf(),
                _ => PathBuf::from("."),
            }
        }
    });
    let dataset = Dataset::open(&root).with_context(|| {
        format!(
            "opening the dataset of the goal examples {}",
            file.display()
        )
    })?;
    examples.check(&dataset)?;
    Ok((examples, dataset, file))
}

//! `meta/tasks.parquet`: the task strings, as LeRobot v3 stores them.
//!
//! LeRobot writes this file with pandas, `pd.DataFrame({"task_index": [...]}, index=tasks)`
//! then `to_parquet`, so the task string is the DataFrame's *index*, and it reads a frame's task
//! back as `tasks.iloc[task_index].name`. A parquet file only restores an index through the
//! `pandas` schema metadata, so we write that metadata (naming the `task` column as the index,
//! as recent LeRobot does with `pd.Index(tasks, name="task")`); without it pandas would give a
//! RangeIndex and LeRobot would hand out integers instead of task strings.
//! Reading accepts this layout, LeRobot 0.4's unnamed index (`__index_level_0__`), or a plain
//! `task` column.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::RecordBatch;
use arrow_array::{ArrayRef, Int64Array, StringArray};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::columns::{column, i64_values, read_parquet, string_values};
use crate::error::{DataError, Result};

/// The `pandas` metadata pyarrow writes for a frame with one int64 column and a string index
/// named `task`.
fn pandas_metadata() -> String {
    serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [{
            "name": null, "field_name": null, "pandas_type": "unicode",
            "numpy_type": "object", "metadata": {"encoding": "UTF-8"}
        }],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
             "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode",
             "numpy_type": "object", "metadata": null}
        ],
        "creator": {"library": "disco-data", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0"
    })
    .to_string()
}

/// Writes `tasks` (task i has `task_index` i).
pub(crate) fn write_tasks(path: &Path, tasks: &[String]) -> Result<()> {
    let meta = pandas_metadata();
    let schema = Arc::new(Schema::new_with_metadata(
        vec![
            Field::new("task_index", DataType::Int64, true),
            Field::new("task", DataType::Utf8, true),
        ],
        [("pandas".to_string(), meta.clone())],
    ));
    let index: ArrayRef = Arc::new(Int64Array::from_iter_values(0..tasks.len() as i64));
    let names: ArrayRef = Arc::new(StringArray::from_iter_values(tasks));
    let batch = RecordBatch::try_new(schema.clone(), vec![index, names])
        .map_err(|e| DataError::arrow(path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata(Some(vec![KeyValue::new("pandas".into(), meta)]))
        .build();
    let file = File::create(path).map_err(|e| DataError::io(path, e))?;
    let mut w =
        ArrowWriter::try_new(file, schema, Some(props)).map_err(|e| DataError::parquet(path, e))?;
    w.write(&batch).map_err(|e| DataError::parquet(path, e))?;
    w.close().map_err(|e| DataError::parquet(path, e))?;
    Ok(())
}

/// Reads the task strings, ordered by `task_index` (which must be 0..n).
pub(crate) fn read_tasks(path: &Path) -> Result<Vec<String>> {
    let mut indexed: Vec<(i64, String)> = Vec::new();
    for batch in read_parquet(path)? {
        let index = i64_values(column(&batch, "task_index", path)?, "task_index", path)?;
        let name = ["task", "__index_level_0__"]
            .into_iter()
            .find(|n| batch.column_by_name(n).is_some())
            .ok_or_else(|| DataError::invalid(path, "missing column 'task' (the task strings)"))?;
        let strings = string_values(column(&batch, name, path)?, name, path)?;
        indexed.extend(index.into_iter().zip(strings));
    }
    indexed.sort_by_key(|(i, _)| *i);
    for (pos, (i, _)) in indexed.iter().enumerate() {
        if *i != pos as i64 {
            return Err(DataError::invalid(
                path,
                format!("task_index values are not 0..{}", indexed.len()),
            ));
        }
    }
    Ok(indexed.into_iter().map(|(_, s)| s).collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tasks_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("tasks.parquet");
        let tasks = vec!["open the drawer".to_string(), "play".to_string()];
        write_tasks(&p, &tasks).unwrap();
        assert_eq!(read_tasks(&p).unwrap(), tasks);
    }
}

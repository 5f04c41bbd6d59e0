//! Arrow column encoding shared by the writer and the reader.
//!
//! A length-1 feature is a plain scalar column and a length-n feature a
//! `FixedSizeList<item: dtype>[n]`: HF `datasets` maps LeRobot shapes `[1]` and `[n]` to
//! `Value(dtype)` and `Sequence(length=n)`, whose Arrow types these are exactly, so LeRobot
//! loads the files without casting. The reader also accepts variable-length lists whose rows
//! all have the right length, which is what some other writers produce.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, GenericListArray, Int64Array,
    LargeListArray, LargeStringArray, ListArray, ListBuilder, OffsetSizeTrait, PrimitiveArray,
    StringArray, StringBuilder,
};
use arrow::datatypes::{ArrowPrimitiveType, DataType, Field, FieldRef, Float32Type, Int64Type};
use arrow::record_batch::RecordBatch;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;

use crate::error::{DataError, Result};
use crate::spec::Dtype;

fn primitive(dtype: Dtype) -> DataType {
    match dtype {
        Dtype::Float32 => DataType::Float32,
        Dtype::Int64 => DataType::Int64,
    }
}

/// The Arrow field of a `dim`-long feature.
pub(crate) fn field(name: &str, dtype: Dtype, dim: usize) -> Field {
    if dim == 1 {
        Field::new(name, primitive(dtype), true)
    } else {
        Field::new(
            name,
            DataType::new_fixed_size_list(primitive(dtype), dim as i32, true),
            true,
        )
    }
}

fn wrap(values: ArrayRef, dtype: Dtype, dim: usize) -> ArrayRef {
    if dim == 1 {
        values
    } else {
        let item: FieldRef = Arc::new(Field::new_list_field(primitive(dtype), true));
        Arc::new(FixedSizeListArray::new(item, dim as i32, values, None))
    }
}

pub(crate) fn f32_column(values: Vec<f32>, dim: usize) -> ArrayRef {
    wrap(Arc::new(Float32Array::from(values)), Dtype::Float32, dim)
}

pub(crate) fn i64_column(values: Vec<i64>, dim: usize) -> ArrayRef {
    wrap(Arc::new(Int64Array::from(values)), Dtype::Int64, dim)
}

/// A `list<double>` column with one list per row (LeRobot's per-episode stats columns).
pub(crate) fn f64_list_column(rows: &[&[f64]]) -> ArrayRef {
    let mut b = ListBuilder::new(arrow::array::Float64Builder::new());
    for r in rows {
        b.values().append_slice(r);
        b.append(true);
    }
    Arc::new(b.finish())
}

pub(crate) fn i64_list_column(rows: &[&[i64]]) -> ArrayRef {
    let mut b = ListBuilder::new(arrow::array::Int64Builder::new());
    for r in rows {
        b.values().append_slice(r);
        b.append(true);
    }
    Arc::new(b.finish())
}

pub(crate) fn string_list_column(rows: &[Vec<String>]) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for r in rows {
        for s in r {
            b.values().append_value(s);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

/// Reads every row of a parquet file into record batches.
pub(crate) fn read_parquet(path: &Path) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let reader = ParquetRecordBatchReaderBuilder::try_new(file)
        .map_err(|e| DataError::parquet(path, e))?
        .with_batch_size(64 * 1024)
        .build()
        .map_err(|e| DataError::parquet(path, e))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| DataError::arrow(path, e))
}

/// The column `name` of `batch`, or an error naming the file and the column.
pub(crate) fn column<'a>(batch: &'a RecordBatch, name: &str, path: &Path) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| DataError::invalid(path, format!("missing column '{name}'")))
}

fn no_nulls(a: &dyn Array, name: &str, path: &Path) -> Result<()> {
    if a.null_count() > 0 {
        return Err(DataError::invalid(
            path,
            format!("column '{name}' has {} null values", a.null_count()),
        ));
    }
    Ok(())
}

/// The flat values of a `List` / `LargeList` column (offsets of type `O`) whose every row holds
/// `dim` items; the error text describes the first row that does not.
fn variable_list_values<O: OffsetSizeTrait>(
    a: &ArrayRef,
    dim: usize,
) -> std::result::Result<ArrayRef, String> {
    let l = a
        .as_any()
        .downcast_ref::<GenericListArray<O>>()
        .expect("type checked");
    let offs = l.value_offsets();
    if let Some(w) = offs
        .windows(2)
        .find(|w| w[1].as_usize() - w[0].as_usize() != dim)
    {
        return Err(format!(
            "a row with {} values",
            w[1].as_usize() - w[0].as_usize()
        ));
    }
    Ok(l.values().slice(offs[0].as_usize(), l.len() * dim))
}

/// The flat values of a list-like column whose every row holds `dim` items.
fn flat_values(a: &ArrayRef, dim: usize, name: &str, path: &Path) -> Result<ArrayRef> {
    let wrong = |found: String| {
        DataError::invalid(
            path,
            format!("column '{name}' has {found}, info.json declares shape [{dim}]"),
        )
    };
    no_nulls(a.as_ref(), name, path)?;
    match a.data_type() {
        DataType::FixedSizeList(_, n) => {
            if *n as usize != dim {
                return Err(wrong(format!("{n} values per frame")));
            }
            let l = a
                .as_any()
                .downcast_ref::<FixedSizeListArray>()
                .expect("type checked");
            // A sliced list array shares its child: take the window this array covers.
            Ok(l.values().slice(l.offset() * dim, l.len() * dim))
        }
        DataType::List(_) => variable_list_values::<i32>(a, dim).map_err(wrong),
        DataType::LargeList(_) => variable_list_values::<i64>(a, dim).map_err(wrong),
        _ if dim == 1 => Ok(a.clone()),
        other => Err(wrong(format!("type {other}"))),
    }
}

/// Appends the values of a `dim`-long feature column of primitive type `T` to `out`.
fn extend_primitive<T: ArrowPrimitiveType>(
    out: &mut Vec<T::Native>,
    a: &ArrayRef,
    dim: usize,
    name: &str,
    path: &Path,
) -> Result<()> {
    let v = flat_values(a, dim, name, path)?;
    no_nulls(v.as_ref(), name, path)?;
    let f = v
        .as_any()
        .downcast_ref::<PrimitiveArray<T>>()
        .ok_or_else(|| {
            DataError::invalid(
                path,
                format!(
                    "column '{name}' holds {}, expected {}",
                    v.data_type(),
                    T::DATA_TYPE
                ),
            )
        })?;
    out.extend_from_slice(f.values());
    Ok(())
}

/// Appends the values of a `dim`-long float32 feature column to `out`.
pub(crate) fn extend_f32(
    out: &mut Vec<f32>,
    a: &ArrayRef,
    dim: usize,
    name: &str,
    path: &Path,
) -> Result<()> {
    extend_primitive::<Float32Type>(out, a, dim, name, path)
}

/// Appends the values of a `dim`-long int64 feature column to `out`.
pub(crate) fn extend_i64(
    out: &mut Vec<i64>,
    a: &ArrayRef,
    dim: usize,
    name: &str,
    path: &Path,
) -> Result<()> {
    extend_primitive::<Int64Type>(out, a, dim, name, path)
}

/// Reads a scalar integer column of a metadata table.
pub(crate) fn i64_values(a: &ArrayRef, name: &str, path: &Path) -> Result<Vec<i64>> {
    let mut out = Vec::with_capacity(a.len());
    extend_i64(&mut out, a, 1, name, path)?;
    Ok(out)
}

/// Reads a string column (utf8 or large utf8).
pub(crate) fn string_values(a: &ArrayRef, name: &str, path: &Path) -> Result<Vec<String>> {
    no_nulls(a.as_ref(), name, path)?;
    if let Some(s) = a.as_any().downcast_ref::<StringArray>() {
        Ok(s.iter()
            .map(|v| v.unwrap_or_default().to_string())
            .collect())
    } else if let Some(s) = a.as_any().downcast_ref::<LargeStringArray>() {
        Ok(s.iter()
            .map(|v| v.unwrap_or_default().to_string())
            .collect())
    } else {
        Err(DataError::invalid(
            path,
            format!("column '{name}' holds {}, expected strings", a.data_type()),
        ))
    }
}

/// Reads a `list<string>` column (the episodes table's `tasks`).
pub(crate) fn string_list_values(
    a: &ArrayRef,
    name: &str,
    path: &Path,
) -> Result<Vec<Vec<String>>> {
    no_nulls(a.as_ref(), name, path)?;
    let (offsets, values): (Vec<usize>, ArrayRef) = match a.data_type() {
        DataType::List(_) => {
            let l = a
                .as_any()
                .downcast_ref::<ListArray>()
                .expect("type checked");
            (
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            )
        }
        DataType::LargeList(_) => {
            let l = a
                .as_any()
                .downcast_ref::<LargeListArray>()
                .expect("type checked");
            (
                l.value_offsets().iter().map(|&o| o as usize).collect(),
                l.values().clone(),
            )
        }
        other => {
            return Err(DataError::invalid(
                path,
                format!("column '{name}' holds {other}, expected list<string>"),
            ))
        }
    };
    let strings = string_values(&values, name, path)?;
    Ok(offsets
        .windows(2)
        .map(|w| strings[w[0]..w[1]].to_vec())
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use arrow::array::{Float32Builder, GenericListBuilder};

    fn list<O: OffsetSizeTrait>(rows: &[&[f32]]) -> ArrayRef {
        let mut b = GenericListBuilder::<O, _>::new(Float32Builder::new());
        for r in rows {
            b.values().append_slice(r);
            b.append(true);
        }
        Arc::new(b.finish())
    }

    #[test]
    fn list_and_large_list_columns_read_like_fixed_size_ones() {
        let path = Path::new("data/x.parquet");
        for a in [
            list::<i32>(&[&[1.0, 2.0], &[3.0, 4.0]]),
            list::<i64>(&[&[1.0, 2.0], &[3.0, 4.0]]),
        ] {
            let mut out = Vec::new();
            extend_f32(&mut out, &a.slice(1, 1), 2, "action", path).unwrap();
            assert_eq!(out, [3.0, 4.0], "a sliced array reads only its own rows");
            let err = extend_f32(
                &mut out,
                &list::<i32>(&[&[1.0, 2.0], &[3.0]]),
                2,
                "action",
                path,
            )
            .unwrap_err();
            assert!(err.to_string().contains("a row with 1 values"), "{err}");
        }
    }
}

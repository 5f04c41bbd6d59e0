//! Arrow column encoding shared by the writer and the reader.
//!
//! A length-1 feature is a plain scalar column and a length-n feature a
//! `FixedSizeList<item: dtype>[n]`: HF `datasets` maps LeRobot shapes `[1]` and `[n]` to
//! `Value(dtype)` and `Sequence(length=n)`, whose Arrow types these are exactly, so LeRobot
//! loads the files without casting. The reader also accepts variable-length lists whose rows
//! all have the right length, which is what some other writers produce.
//!
//! An image feature is HF `datasets.Image()`'s Arrow type, `struct<bytes: binary, path:
//! string>`, one PNG file per row with `path` null. The reader also accepts `large_binary`
//! bytes and ignores `path` when bytes are present.

use std::fs::File;
use std::ops::Range;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::types::{ArrowPrimitiveType, Float32Type, Int64Type};
use arrow_array::RecordBatch;
use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, GenericListArray,
    Int64Array, LargeBinaryArray, LargeListArray, LargeStringArray, ListArray, OffsetSizeTrait,
    PrimitiveArray, StringArray, StructArray,
};
use arrow_buffer::{Buffer, NullBuffer, OffsetBuffer};
use arrow_schema::{DataType, Field, FieldRef, Fields};
use parquet::arrow::arrow_reader::{ParquetRecordBatchReaderBuilder, RowSelection, RowSelector};
use parquet::arrow::ProjectionMask;

use crate::error::{DataError, Result};
use crate::spec::Dtype;

use crate::episode::ImageColumn;

fn primitive(dtype: Dtype) -> DataType {
    match dtype {
        Dtype::Float32 => DataType::Float32,
        Dtype::Int64 => DataType::Int64,
        Dtype::Image => unreachable!("image columns are structs"),
    }
}

/// The sub-fields of an image column: HF `datasets.Image()`'s `{bytes, path}`.
fn image_fields() -> Fields {
    Fields::from(vec![
        Field::new("bytes", DataType::Binary, true),
        Field::new("path", DataType::Utf8, true),
    ])
}

/// The Arrow field of a `dim`-long feature (or of an image feature).
pub(crate) fn field(name: &str, dtype: Dtype, dim: usize) -> Field {
    if dtype == Dtype::Image {
        Field::new(name, DataType::Struct(image_fields()), true)
    } else if dim == 1 {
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

/// An image column: one `{bytes: PNG, path: null}` struct per frame.
pub(crate) fn image_column(col: &ImageColumn) -> ArrayRef {
    let n = col.ends.len();
    let offsets = std::iter::once(0i32)
        .chain(col.ends.iter().map(|&e| e as i32))
        .collect::<Vec<i32>>();
    let bytes = BinaryArray::new(
        OffsetBuffer::new(offsets.into()),
        Buffer::from_slice_ref(&col.bytes),
        None,
    );
    let paths = StringArray::new_null(n);
    Arc::new(StructArray::new(
        image_fields(),
        vec![Arc::new(bytes), Arc::new(paths)],
        None,
    ))
}

/// Checks that `dt` can be an image column (a struct with `bytes` of binary type).
pub(crate) fn check_image_type(dt: &DataType, name: &str, path: &Path) -> Result<()> {
    let ok = match dt {
        DataType::Struct(fields) => fields.iter().any(|f| {
            f.name() == "bytes" && matches!(f.data_type(), DataType::Binary | DataType::LargeBinary)
        }),
        _ => false,
    };
    if ok {
        Ok(())
    } else {
        Err(DataError::invalid(
            path,
            format!(
                "column '{name}' holds {dt}, info.json declares an image (struct<bytes: binary, path: string>)"
            ),
        ))
    }
}

/// Calls `f(row, png)` for every row of an image column, in order.
pub(crate) fn for_each_png(
    a: &ArrayRef,
    name: &str,
    path: &Path,
    mut f: impl FnMut(usize, &[u8]) -> Result<()>,
) -> Result<()> {
    check_image_type(a.data_type(), name, path)?;
    let s = a
        .as_any()
        .downcast_ref::<StructArray>()
        .expect("type checked");
    let bytes = s.column_by_name("bytes").expect("type checked");
    let nulls: Option<NullBuffer> = NullBuffer::union(s.nulls(), bytes.nulls());
    let missing = |row: usize| {
        DataError::invalid(
            path,
            format!("column '{name}' row {row} has no image bytes (only embedded images are read)"),
        )
    };
    let is_null = |row: usize| nulls.as_ref().is_some_and(|n| n.is_null(row));
    if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
        for row in 0..b.len() {
            if is_null(row) {
                return Err(missing(row));
            }
            f(row, b.value(row))?;
        }
    } else if let Some(b) = bytes.as_any().downcast_ref::<LargeBinaryArray>() {
        for row in 0..b.len() {
            if is_null(row) {
                return Err(missing(row));
            }
            f(row, b.value(row))?;
        }
    }
    Ok(())
}

/// A column of per-row stats nested to `shape` (`list<double>` for `[n]`,
/// `list<list<list<double>>>` for an image's `[3, 1, 1]`), as LeRobot writes numpy arrays of
/// that shape into its per-episode stats columns. Every row holds `shape.product()` values.
pub(crate) fn f64_nested_list_column(rows: &[&[f64]], shape: &[usize]) -> ArrayRef {
    let values: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    let mut array: ArrayRef = Arc::new(Float64Array::from(values));
    for &len in shape.iter().rev() {
        let lists = array.len() / len.max(1);
        let offsets: Vec<i32> = (0..=lists).map(|i| (i * len) as i32).collect();
        let item = Arc::new(Field::new_list_field(array.data_type().clone(), true));
        array = Arc::new(ListArray::new(
            item,
            OffsetBuffer::new(offsets.into()),
            array,
            None,
        ));
    }
    array
}

/// A `list<double>` column with one list per row (LeRobot's per-episode stats columns).
pub(crate) fn f64_list_column(rows: &[&[f64]]) -> ArrayRef {
    let mut b = ListBuilder::new(arrow_array::builder::Float64Builder::new());
    for r in rows {
        b.values().append_slice(r);
        b.append(true);
    }
    Arc::new(b.finish())
}

pub(crate) fn i64_list_column(rows: &[&[i64]]) -> ArrayRef {
    let mut b = ListBuilder::new(arrow_array::builder::Int64Builder::new());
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
    read_parquet_without(path, &[])
}

/// Reads every row of a parquet file into record batches, leaving out the image columns
/// `images` (after checking that they exist and have an image type): images are read on
/// request, not held in memory.
pub(crate) fn read_parquet_without(path: &Path, images: &[&str]) -> Result<Vec<RecordBatch>> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let mut builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| DataError::parquet(path, e))?;
    if !images.is_empty() {
        let schema = builder.schema().clone();
        for name in images {
            let f = schema
                .field_with_name(name)
                .map_err(|_| DataError::invalid(path, format!("missing column '{name}'")))?;
            check_image_type(f.data_type(), name, path)?;
        }
        let keep = (0..schema.fields().len())
            .filter(|&i| !images.contains(&schema.field(i).name().as_str()));
        let mask = ProjectionMask::roots(builder.parquet_schema(), keep);
        builder = builder.with_projection(mask);
    }
    let reader = builder
        .with_batch_size(64 * 1024)
        .build()
        .map_err(|e| DataError::parquet(path, e))?;
    reader
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(|e| DataError::arrow(path, e))
}

/// Calls `f(row, png)` for rows `rows` (file-local) of the image column `name` of a data file,
/// reading only the row groups that hold them.
pub(crate) fn read_png_rows(
    path: &Path,
    name: &str,
    rows: Range<usize>,
    mut f: impl FnMut(usize, &[u8]) -> Result<()>,
) -> Result<()> {
    let file = File::open(path).map_err(|e| DataError::io(path, e))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| DataError::parquet(path, e))?;
    let index = builder
        .schema()
        .index_of(name)
        .map_err(|_| DataError::invalid(path, format!("missing column '{name}'")))?;
    let (mut groups, mut first, mut last, mut at) = (Vec::new(), None, 0, 0);
    for (g, rg) in builder.metadata().row_groups().iter().enumerate() {
        let n = rg.num_rows().max(0) as usize;
        if at < rows.end && at + n > rows.start {
            groups.push(g);
            first.get_or_insert(at);
            last = at + n;
        }
        at += n;
    }
    let Some(first) = first else {
        return Err(DataError::invalid(
            path,
            format!("has {at} rows, rows {rows:?} were asked for"),
        ));
    };
    if rows.end > last {
        return Err(DataError::invalid(
            path,
            format!("has {at} rows, rows {rows:?} were asked for"),
        ));
    }
    let selection = RowSelection::from(vec![
        RowSelector::skip(rows.start - first),
        RowSelector::select(rows.len()),
        RowSelector::skip(last - rows.end),
    ]);
    let mask = ProjectionMask::roots(builder.parquet_schema(), [index]);
    let reader = builder
        .with_row_groups(groups)
        .with_projection(mask)
        .with_row_selection(selection)
        .with_batch_size(1024)
        .build()
        .map_err(|e| DataError::parquet(path, e))?;
    let mut row = rows.start;
    for batch in reader {
        let batch = batch.map_err(|e| DataError::arrow(path, e))?;
        for_each_png(batch.column(0), name, path, |i, png| f(row + i, png))?;
        row += batch.num_rows();
    }
    if row != rows.end {
        return Err(DataError::invalid(
            path,
            format!(
                "column '{name}': read rows {}..{row}, expected {rows:?}",
                rows.start
            ),
        ));
    }
    Ok(())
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
    use arrow_array::builder::{Float32Builder, GenericListBuilder};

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

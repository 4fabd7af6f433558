//! Parquet columns as plain vectors. LeRobot writes `fixed_size_list<float>` for vector
//! features and `struct<bytes, path>` for images; other tools write `list`/`large_list` and
//! float64, so every reader here accepts all of them and checks widths against info.json.

use std::fs::File;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow_array::cast::AsArray;
use arrow_array::types::{Float32Type, Int64Type};
use arrow_array::{Array, ArrayRef, RecordBatch};
use arrow_schema::DataType;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ProjectionMask;

use crate::error::{io_err, DatasetError, Result};

/// One parquet file's footer: row groups and top-level column names.
pub struct ParquetFile {
    pub path: PathBuf,
    /// Rows in each row group (LeRobot writes one row group per episode).
    pub group_rows: Vec<usize>,
    pub columns: Vec<String>,
}

impl ParquetFile {
    pub fn open(path: &Path) -> Result<Self> {
        let b = builder(path)?;
        let group_rows = b
            .metadata()
            .row_groups()
            .iter()
            .map(|g| g.num_rows() as usize)
            .collect();
        let columns = b
            .schema()
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect();
        Ok(Self {
            path: path.to_owned(),
            group_rows,
            columns,
        })
    }

    pub fn num_rows(&self) -> usize {
        self.group_rows.iter().sum()
    }

    /// Reads the named top-level columns of the given row groups (all when `None`).
    pub fn read(&self, columns: &[&str], groups: Option<Vec<usize>>) -> Result<Vec<RecordBatch>> {
        for c in columns {
            if !self.columns.iter().any(|x| x == c) {
                return Err(DatasetError::Column {
                    path: self.path.clone(),
                    column: (*c).into(),
                    msg: "missing".into(),
                });
            }
        }
        let b = builder(&self.path)?;
        let roots: Vec<usize> = b
            .schema()
            .fields()
            .iter()
            .enumerate()
            .filter(|(_, f)| columns.contains(&f.name().as_str()))
            .map(|(i, _)| i)
            .collect();
        let mask = ProjectionMask::roots(b.parquet_schema(), roots);
        let mut b = b.with_projection(mask).with_batch_size(8192);
        if let Some(g) = groups {
            b = b.with_row_groups(g);
        }
        let reader = b.build().map_err(|e| pq_err(&self.path, e))?;
        reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| pq_err(&self.path, e))
    }
}

fn builder(path: &Path) -> Result<ParquetRecordBatchReaderBuilder<File>> {
    let f = File::open(path).map_err(io_err(path))?;
    ParquetRecordBatchReaderBuilder::try_new(f).map_err(|e| pq_err(path, e))
}

fn pq_err(path: &Path, e: impl std::fmt::Display) -> DatasetError {
    DatasetError::Parquet {
        path: path.to_owned(),
        msg: e.to_string(),
    }
}

fn col_err(path: &Path, column: &str, msg: impl Into<String>) -> DatasetError {
    DatasetError::Column {
        path: path.to_owned(),
        column: column.to_owned(),
        msg: msg.into(),
    }
}

fn column<'a>(path: &Path, batch: &'a RecordBatch, name: &str) -> Result<&'a ArrayRef> {
    batch
        .column_by_name(name)
        .ok_or_else(|| col_err(path, name, "missing"))
}

fn cast(path: &Path, name: &str, a: &ArrayRef, to: &DataType) -> Result<ArrayRef> {
    if a.null_count() > 0 {
        return Err(col_err(
            path,
            name,
            format!("{} null values", a.null_count()),
        ));
    }
    arrow_cast::cast(a, to).map_err(|e| {
        col_err(
            path,
            name,
            format!("cannot read {} as {to}: {e}", a.data_type()),
        )
    })
}

/// An integer column (any integer width) as i64.
pub fn i64_column(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Vec<i64>> {
    let mut out = Vec::new();
    for b in batches {
        let a = cast(path, name, column(path, b, name)?, &DataType::Int64)?;
        out.extend_from_slice(a.as_primitive::<Int64Type>().values());
    }
    Ok(out)
}

/// A float column (f32 or f64; f64 is rounded to f32 as LeRobot's torch tensors are).
pub fn f32_column(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    for b in batches {
        let a = cast(path, name, column(path, b, name)?, &DataType::Float32)?;
        out.extend_from_slice(a.as_primitive::<Float32Type>().values());
    }
    Ok(out)
}

/// A f64 column (LeRobot's `from/to_timestamp` are doubles).
pub fn f64_column(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Vec<f64>> {
    let mut out = Vec::new();
    for b in batches {
        let a = cast(path, name, column(path, b, name)?, &DataType::Float64)?;
        out.extend_from_slice(a.as_primitive::<arrow_array::types::Float64Type>().values());
    }
    Ok(out)
}

/// A vector feature of width `dim`, flattened row-major. Scalar columns count as width 1.
pub fn vector_column(
    path: &Path,
    batches: &[RecordBatch],
    name: &str,
    dim: usize,
) -> Result<Vec<f32>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(path, b, name)?;
        if a.null_count() > 0 {
            return Err(col_err(path, name, format!("{} null rows", a.null_count())));
        }
        let (values, lens): (ArrayRef, Vec<usize>) = match a.data_type() {
            DataType::FixedSizeList(_, n) => {
                let l = a.as_fixed_size_list();
                (
                    l.values()
                        .slice(l.offset() * *n as usize, l.len() * *n as usize),
                    vec![*n as usize; l.len()],
                )
            }
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                let o = l.value_offsets();
                let (s, e) = (o[0] as usize, o[l.len()] as usize);
                (
                    l.values().slice(s, e - s),
                    o.windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
                )
            }
            DataType::LargeList(_) => {
                let l = a.as_list::<i64>();
                let o = l.value_offsets();
                let (s, e) = (o[0] as usize, o[l.len()] as usize);
                (
                    l.values().slice(s, e - s),
                    o.windows(2).map(|w| (w[1] - w[0]) as usize).collect(),
                )
            }
            t if t.is_numeric() || *t == DataType::Boolean => (a.clone(), vec![1; a.len()]),
            t => {
                return Err(col_err(
                    path,
                    name,
                    format!("type {t} is not a numeric vector"),
                ))
            }
        };
        if let Some((row, n)) = lens.iter().enumerate().find(|(_, &n)| n != dim) {
            return Err(col_err(
                path,
                name,
                format!("row {row} has {n} values, info.json declares {dim}"),
            ));
        }
        let v = cast(path, name, &values, &DataType::Float32)?;
        out.extend_from_slice(v.as_primitive::<Float32Type>().values());
    }
    Ok(out)
}

/// A string column (utf8 or large utf8).
pub fn string_column(path: &Path, batches: &[RecordBatch], name: &str) -> Result<Vec<String>> {
    let mut out = Vec::new();
    for b in batches {
        let a = cast(path, name, column(path, b, name)?, &DataType::Utf8)?;
        out.extend(
            a.as_string::<i32>()
                .iter()
                .map(|s| s.unwrap_or_default().to_owned()),
        );
    }
    Ok(out)
}

/// A `list<string>` column (episodes' `tasks`).
pub fn string_list_column(
    path: &Path,
    batches: &[RecordBatch],
    name: &str,
) -> Result<Vec<Vec<String>>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(path, b, name)?;
        let list = arrow_cast::cast(
            a,
            &DataType::List(Arc::new(arrow_schema::Field::new(
                "item",
                DataType::Utf8,
                true,
            ))),
        )
        .map_err(|e| col_err(path, name, format!("not a list of strings: {e}")))?;
        let l = list.as_list::<i32>();
        for i in 0..l.len() {
            let v = l.value(i);
            out.push(
                v.as_string::<i32>()
                    .iter()
                    .map(|s| s.unwrap_or_default().to_owned())
                    .collect(),
            );
        }
    }
    Ok(out)
}

/// An image column: `struct<bytes: binary, path: string>` (HF `datasets.Image`) or raw binary.
pub fn image_bytes_column(
    path: &Path,
    batches: &[RecordBatch],
    name: &str,
) -> Result<Vec<Vec<u8>>> {
    let mut out = Vec::new();
    for b in batches {
        let a = column(path, b, name)?;
        let bytes: ArrayRef = match a.data_type() {
            DataType::Struct(_) => a
                .as_struct()
                .column_by_name("bytes")
                .cloned()
                .ok_or_else(|| col_err(path, name, "image struct has no `bytes` field"))?,
            _ => a.clone(),
        };
        let bin = arrow_cast::cast(&bytes, &DataType::LargeBinary).map_err(|e| {
            col_err(
                path,
                name,
                format!("image bytes of type {}: {e}", bytes.data_type()),
            )
        })?;
        let bin = bin.as_binary::<i64>();
        for i in 0..bin.len() {
            if bin.is_null(i) {
                return Err(col_err(path, name, format!("row {i}: image bytes are null (an image stored by path only is not supported)")));
            }
            out.push(bin.value(i).to_vec());
        }
    }
    Ok(out)
}

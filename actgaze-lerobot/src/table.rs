//! Parquet through the Apache Arrow crates: writing record batches (snappy) and reading columns
//! with their type and length checked, each failure naming the file and the column.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Arc;

use arrow_array::{
    Array, ArrayRef, BinaryArray, FixedSizeListArray, Float32Array, Float64Array, Int32Array,
    Int64Array, LargeBinaryArray, LargeListArray, LargeStringArray, ListArray, RecordBatch,
    StringArray, StructArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::Compression;
use parquet::file::properties::WriterProperties;

use crate::error::{LeRobotError, Result};

/// An image column as `datasets.Image` stores it: a struct of the encoded `bytes` and a
/// `path` (null here, the bytes being inline), one row per frame.
pub fn image_column(encoded: Vec<Vec<u8>>) -> ArrayRef {
    let n = encoded.len();
    let bytes: ArrayRef = Arc::new(BinaryArray::from_iter_values(encoded));
    let paths: ArrayRef = Arc::new(StringArray::from(vec![None::<&str>; n]));
    Arc::new(StructArray::from(vec![
        (Arc::new(Field::new("bytes", DataType::Binary, true)), bytes),
        (Arc::new(Field::new("path", DataType::Utf8, true)), paths),
    ]))
}

/// A named column for [`write_parquet`].
pub type Column = (String, ArrayRef);

/// A `fixed_size_list<element: float32>[width]` column from row-major `values` (what `datasets`
/// writes for a feature of shape `[width]`).
pub fn f32_rows(values: Vec<f32>, width: usize) -> ArrayRef {
    let item = Arc::new(Field::new("element", DataType::Float32, true));
    let values: ArrayRef = Arc::new(Float32Array::from(values));
    Arc::new(
        FixedSizeListArray::try_new(item, width as i32, values, None)
            .expect("values.len() is a multiple of width by construction"),
    )
}

/// A `fixed_size_list<int64>[width]` column from row-major `values`.
pub fn i64_rows(values: Vec<i64>, width: usize) -> ArrayRef {
    let item = Arc::new(Field::new("element", DataType::Int64, true));
    let values: ArrayRef = Arc::new(Int64Array::from(values));
    Arc::new(
        FixedSizeListArray::try_new(item, width as i32, values, None)
            .expect("values.len() is a multiple of width by construction"),
    )
}

/// Writes `columns` as one parquet file (snappy) at `path`, with `metadata` in the schema's
/// key-value metadata (e.g. pandas' index description).
///
/// # Errors
/// [`LeRobotError::Parquet`] / [`LeRobotError::Io`] naming the file.
pub fn write_parquet(
    path: &Path,
    columns: Vec<Column>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    let fields: Vec<Field> = columns
        .iter()
        .map(|(name, a)| Field::new(name, a.data_type().clone(), true))
        .collect();
    let schema = Arc::new(Schema::new_with_metadata(fields, metadata));
    let arrays: Vec<ArrayRef> = columns.into_iter().map(|(_, a)| a).collect();
    let batch =
        RecordBatch::try_new(schema.clone(), arrays).map_err(|e| LeRobotError::parquet(path, e))?;
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| LeRobotError::io("create directory", dir, e))?;
    }
    let file = std::fs::File::create(path).map_err(|e| LeRobotError::io("create", path, e))?;
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .build();
    let mut writer = ArrowWriter::try_new(file, schema, Some(props))
        .map_err(|e| LeRobotError::parquet(path, e))?;
    writer
        .write(&batch)
        .map_err(|e| LeRobotError::parquet(path, e))?;
    writer.close().map_err(|e| LeRobotError::parquet(path, e))?;
    Ok(())
}

/// A parquet file read whole: its batches concatenated per column, and its schema metadata.
#[derive(Debug, Clone)]
pub struct Table {
    /// The file (named in every error).
    pub path: std::path::PathBuf,
    /// The schema.
    pub schema: Arc<Schema>,
    /// The record batches.
    pub batches: Vec<RecordBatch>,
}

impl Table {
    /// Reads the parquet file at `path`.
    ///
    /// # Errors
    /// [`LeRobotError::Io`] when it cannot be opened, [`LeRobotError::Parquet`] when it is not
    /// valid parquet.
    pub fn read(path: &Path) -> Result<Table> {
        let file = std::fs::File::open(path).map_err(|e| LeRobotError::io("open", path, e))?;
        let builder = ParquetRecordBatchReaderBuilder::try_new(file)
            .map_err(|e| LeRobotError::parquet(path, e))?;
        let schema = builder.schema().clone();
        let reader = builder
            .build()
            .map_err(|e| LeRobotError::parquet(path, e))?;
        let batches = reader
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| LeRobotError::parquet(path, e))?;
        Ok(Table {
            path: path.to_path_buf(),
            schema,
            batches,
        })
    }

    /// Number of rows.
    pub fn rows(&self) -> usize {
        self.batches.iter().map(RecordBatch::num_rows).sum()
    }

    /// Whether the file has a column `name`.
    pub fn has(&self, name: &str) -> bool {
        self.schema.field_with_name(name).is_ok()
    }

    /// The column names.
    pub fn names(&self) -> Vec<String> {
        self.schema
            .fields()
            .iter()
            .map(|f| f.name().clone())
            .collect()
    }

    /// [`Table::chunks`], refusing a column that holds nulls.
    fn non_null_chunks(&self, name: &str) -> Result<Vec<ArrayRef>> {
        let chunks = self.chunks(name)?;
        if chunks.iter().any(|a| a.null_count() > 0) {
            return Err(LeRobotError::field(&self.path, name, "holds nulls"));
        }
        Ok(chunks)
    }

    fn chunks(&self, name: &str) -> Result<Vec<ArrayRef>> {
        if !self.has(name) {
            return Err(LeRobotError::field(
                &self.path,
                name,
                format!("no such column (the file has {:?})", self.names()),
            ));
        }
        Ok(self
            .batches
            .iter()
            .filter_map(|b| b.column_by_name(name).cloned())
            .collect())
    }

    fn wrong_type(&self, name: &str, want: &str, found: &DataType) -> LeRobotError {
        LeRobotError::field(
            &self.path,
            name,
            format!("expected {want}, found the parquet/arrow type {found}"),
        )
    }

    /// An image column as LeRobot writes it (`datasets.Image`: a struct of `bytes`, binary, and
    /// `path`, a string), the encoded bytes of each row; a null row or null bytes are an error.
    ///
    /// # Errors
    /// [`LeRobotError::Field`] naming the file and column for a missing column, another type
    /// or a row without bytes.
    pub fn image_bytes(&self, name: &str) -> Result<Vec<Vec<u8>>> {
        let mut out = Vec::with_capacity(self.rows());
        for chunk in self.non_null_chunks(name)? {
            let want = "a struct {bytes: binary, path: string} (an image feature)";
            let s = chunk
                .as_any()
                .downcast_ref::<StructArray>()
                .ok_or_else(|| self.wrong_type(name, want, chunk.data_type()))?;
            let bytes = s
                .column_by_name("bytes")
                .ok_or_else(|| self.wrong_type(name, want, chunk.data_type()))?;
            let row = |i: usize| -> Option<&[u8]> {
                if bytes.is_null(i) {
                    return None;
                }
                if let Some(b) = bytes.as_any().downcast_ref::<BinaryArray>() {
                    Some(b.value(i))
                } else {
                    bytes
                        .as_any()
                        .downcast_ref::<LargeBinaryArray>()
                        .map(|b| b.value(i))
                }
            };
            for i in 0..s.len() {
                let value = row(i).ok_or_else(|| {
                    LeRobotError::field(
                        &self.path,
                        format!("{name}.bytes"),
                        format!(
                            "row {}: no image bytes (binary expected, found {}; an image \
                             stored only as a path is not read)",
                            out.len(),
                            bytes.data_type()
                        ),
                    )
                })?;
                out.push(value.to_vec());
            }
        }
        Ok(out)
    }

    /// An integer column (int64, or int32 widened) as `i64`s; nulls are an error.
    ///
    /// # Errors
    /// [`LeRobotError::Field`] naming the file and column for a missing column, another type
    /// or a null.
    pub fn i64s(&self, name: &str) -> Result<Vec<i64>> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.non_null_chunks(name)? {
            if let Some(v) = a.as_any().downcast_ref::<Int64Array>() {
                out.extend(v.values().iter().copied());
            } else if let Some(v) = a.as_any().downcast_ref::<Int32Array>() {
                out.extend(v.values().iter().map(|&x| x as i64));
            } else {
                return Err(self.wrong_type(name, "int64", a.data_type()));
            }
        }
        Ok(out)
    }

    /// A floating-point column (float32 or float64) as `f64`s; nulls are an error.
    ///
    /// # Errors
    /// As [`Table::i64s`].
    pub fn f64s(&self, name: &str) -> Result<Vec<f64>> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.non_null_chunks(name)? {
            if let Some(v) = a.as_any().downcast_ref::<Float32Array>() {
                out.extend(v.values().iter().map(|&x| x as f64));
            } else if let Some(v) = a.as_any().downcast_ref::<Float64Array>() {
                out.extend(v.values().iter().copied());
            } else {
                return Err(self.wrong_type(name, "float32 or float64", a.data_type()));
            }
        }
        Ok(out)
    }

    /// A string column.
    ///
    /// # Errors
    /// As [`Table::i64s`].
    pub fn strings(&self, name: &str) -> Result<Vec<String>> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.non_null_chunks(name)? {
            if let Some(v) = a.as_any().downcast_ref::<StringArray>() {
                out.extend(v.iter().map(|s| s.unwrap_or_default().to_string()));
            } else if let Some(v) = a.as_any().downcast_ref::<LargeStringArray>() {
                out.extend(v.iter().map(|s| s.unwrap_or_default().to_string()));
            } else {
                return Err(self.wrong_type(name, "string", a.data_type()));
            }
        }
        Ok(out)
    }

    /// A list-of-strings column (the episodes' `tasks`).
    ///
    /// # Errors
    /// As [`Table::i64s`].
    pub fn string_lists(&self, name: &str) -> Result<Vec<Vec<String>>> {
        let mut out = Vec::with_capacity(self.rows());
        for a in self.chunks(name)? {
            let rows: Vec<ArrayRef> = if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
                l.iter()
                    .map(|r| r.unwrap_or_else(|| l.values().slice(0, 0)))
                    .collect()
            } else if let Some(l) = a.as_any().downcast_ref::<LargeListArray>() {
                l.iter()
                    .map(|r| r.unwrap_or_else(|| l.values().slice(0, 0)))
                    .collect()
            } else {
                return Err(self.wrong_type(name, "list<string>", a.data_type()));
            };
            for r in rows {
                let Some(s) = r.as_any().downcast_ref::<StringArray>() else {
                    return Err(self.wrong_type(name, "list<string>", a.data_type()));
                };
                out.push(
                    s.iter()
                        .map(|x| x.unwrap_or_default().to_string())
                        .collect(),
                );
            }
        }
        Ok(out)
    }

    /// A vector column of `width` floats per row (a fixed-size or variable list of float32 or
    /// float64, what `datasets` writes for a feature of shape `[width]`), row-major as `f32`s.
    ///
    /// # Errors
    /// [`LeRobotError::Field`] naming the file and column for a missing column, another type,
    /// a null, or a row of another length than `width`.
    pub fn f32_rows(&self, name: &str, width: usize) -> Result<Vec<f32>> {
        let mut out = Vec::with_capacity(self.rows() * width);
        let mut row = 0usize;
        for a in self.chunks(name)? {
            if a.null_count() > 0 {
                return Err(LeRobotError::field(&self.path, name, "holds null rows"));
            }
            let rows: Vec<ArrayRef> =
                if let Some(l) = a.as_any().downcast_ref::<FixedSizeListArray>() {
                    (0..l.len()).map(|i| l.value(i)).collect()
                } else if let Some(l) = a.as_any().downcast_ref::<ListArray>() {
                    (0..l.len()).map(|i| l.value(i)).collect()
                } else if let Some(l) = a.as_any().downcast_ref::<LargeListArray>() {
                    (0..l.len()).map(|i| l.value(i)).collect()
                } else {
                    return Err(self.wrong_type(
                        name,
                        &format!("a list of {width} float32"),
                        a.data_type(),
                    ));
                };
            for r in rows {
                if r.len() != width {
                    return Err(LeRobotError::field(
                        &self.path,
                        name,
                        format!(
                            "row {row} has {} values, info.json's shape says {width}",
                            r.len()
                        ),
                    ));
                }
                if let Some(v) = r.as_any().downcast_ref::<Float32Array>() {
                    out.extend(v.values().iter().copied());
                } else if let Some(v) = r.as_any().downcast_ref::<Float64Array>() {
                    out.extend(v.values().iter().map(|&x| x as f32));
                } else {
                    return Err(self.wrong_type(
                        name,
                        &format!("a list of {width} float32"),
                        a.data_type(),
                    ));
                }
                row += 1;
            }
        }
        Ok(out)
    }

    /// A vector column of `width` integers per row, row-major.
    ///
    /// # Errors
    /// As [`Table::f32_rows`].
    pub fn i64_rows(&self, name: &str, width: usize) -> Result<Vec<i64>> {
        let mut out = Vec::with_capacity(self.rows() * width);
        let mut row = 0usize;
        for a in self.chunks(name)? {
            let Some(l) = a.as_any().downcast_ref::<FixedSizeListArray>() else {
                return Err(self.wrong_type(
                    name,
                    &format!("a list of {width} int64"),
                    a.data_type(),
                ));
            };
            for i in 0..l.len() {
                let r = l.value(i);
                let Some(v) = r.as_any().downcast_ref::<Int64Array>() else {
                    return Err(self.wrong_type(
                        name,
                        &format!("a list of {width} int64"),
                        a.data_type(),
                    ));
                };
                if v.len() != width {
                    return Err(LeRobotError::field(
                        &self.path,
                        name,
                        format!("row {row} has {} values, expected {width}", v.len()),
                    ));
                }
                out.extend(v.values().iter().copied());
                row += 1;
            }
        }
        Ok(out)
    }
}

//! Writes the Parquet projection of a batch: one file per table, rows in
//! event order (task, then log time), zstd, the explicit Arrow schema of
//! `magma_schemas::tables`, and fixed writer properties so equal batches give
//! equal bytes. Also the readers `lake check` and the tests use.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanBuilder, Float64Builder, Int32Builder, Int64Builder, RecordBatch, StringBuilder,
    TimestampMicrosecondBuilder,
};
use arrow::datatypes::{DataType, Schema, TimeUnit};
use magma_schemas::events::{EVENTS_VERSION, EventKind};
use magma_schemas::tables::{Cell, schema};
use parquet::arrow::ArrowWriter;
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::error::{Error, IoContext, Result};

/// Rows per row group: big enough for scans, small enough to bound memory.
pub const ROW_GROUP_ROWS: usize = 64 * 1024;

pub fn writer_properties() -> WriterProperties {
    WriterProperties::builder()
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(3).expect("level")))
        .set_created_by(crate::library_string())
        .set_max_row_group_row_count(Some(ROW_GROUP_ROWS))
        .set_key_value_metadata(Some(vec![KeyValue::new("magma.events_version".into(), EVENTS_VERSION.to_string())]))
        .build()
}

enum Builder {
    Str(StringBuilder),
    I64(Int64Builder),
    I32(Int32Builder),
    F64(Float64Builder),
    Bool(BooleanBuilder),
    Ts(TimestampMicrosecondBuilder),
}

impl Builder {
    fn new(ty: &DataType, n: usize) -> Builder {
        match ty {
            DataType::Utf8 => Builder::Str(StringBuilder::with_capacity(n, n * 16)),
            DataType::Int64 => Builder::I64(Int64Builder::with_capacity(n)),
            DataType::Int32 => Builder::I32(Int32Builder::with_capacity(n)),
            DataType::Float64 => Builder::F64(Float64Builder::with_capacity(n)),
            DataType::Boolean => Builder::Bool(BooleanBuilder::with_capacity(n)),
            DataType::Timestamp(TimeUnit::Microsecond, tz) => {
                Builder::Ts(TimestampMicrosecondBuilder::with_capacity(n).with_timezone_opt(tz.clone()))
            }
            other => unreachable!("no builder for {other}"),
        }
    }

    fn push(&mut self, c: &Cell, column: &str) {
        match (self, c) {
            (Builder::Str(b), Cell::Str(s)) => b.append_value(s),
            (Builder::Str(b), Cell::Null) => b.append_null(),
            (Builder::I64(b), Cell::I64(x)) => b.append_value(*x),
            (Builder::I64(b), Cell::Null) => b.append_null(),
            (Builder::I32(b), Cell::I32(x)) => b.append_value(*x),
            (Builder::I32(b), Cell::Null) => b.append_null(),
            (Builder::F64(b), Cell::F64(x)) => b.append_value(*x),
            (Builder::Bool(b), Cell::Bool(x)) => b.append_value(*x),
            (Builder::Bool(b), Cell::Null) => b.append_null(),
            (Builder::Ts(b), Cell::Ts(x)) => b.append_value(*x),
            (_, c) => unreachable!("cell {c:?} does not fit column {column}"),
        }
    }

    fn finish(self) -> ArrayRef {
        match self {
            Builder::Str(mut b) => Arc::new(b.finish()),
            Builder::I64(mut b) => Arc::new(b.finish()),
            Builder::I32(mut b) => Arc::new(b.finish()),
            Builder::F64(mut b) => Arc::new(b.finish()),
            Builder::Bool(mut b) => Arc::new(b.finish()),
            Builder::Ts(mut b) => Arc::new(b.finish()),
        }
    }
}

/// Rows of one table, in the order they will be written.
pub fn record_batch(kind: EventKind, rows: &[Vec<Cell>]) -> RecordBatch {
    let schema: Arc<Schema> = schema(kind);
    let mut builders: Vec<Builder> = schema.fields().iter().map(|f| Builder::new(f.data_type(), rows.len())).collect();
    for r in rows {
        assert_eq!(
            r.len(),
            builders.len(),
            "{} row has {} cells for {} columns",
            kind.table(),
            r.len(),
            builders.len()
        );
        for ((b, c), f) in builders.iter_mut().zip(r).zip(schema.fields()) {
            b.push(c, f.name());
        }
    }
    let cols: Vec<ArrayRef> = builders.into_iter().map(Builder::finish).collect();
    RecordBatch::try_new(schema, cols).expect("columns match the schema")
}

/// Writes `rows` of `kind` to `path`; returns the row count.
pub fn write_table(path: &Path, kind: EventKind, rows: &[Vec<Cell>]) -> Result<u64> {
    let f = File::create(path).at(path)?;
    let batch = record_batch(kind, rows);
    let mut w =
        ArrowWriter::try_new(f, batch.schema(), Some(writer_properties())).map_err(|e| Error::corrupt(path, e))?;
    w.write(&batch).map_err(|e| Error::corrupt(path, e))?;
    let f = w.into_inner().map_err(|e| Error::corrupt(path, e))?;
    f.sync_all().at(path)?;
    Ok(rows.len() as u64)
}

/// Reads a whole Parquet file: its schema and all rows as record batches.
pub fn read_table(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    let f = File::open(path).at(path)?;
    let b = ParquetRecordBatchReaderBuilder::try_new(f)
        .map_err(|e| Error::corrupt(path, format!("unreadable Parquet: {e}")))?;
    let schema = b.schema().clone();
    let reader = b.build().map_err(|e| Error::corrupt(path, format!("unreadable Parquet: {e}")))?;
    let mut out = Vec::new();
    for batch in reader {
        out.push(batch.map_err(|e| Error::corrupt(path, format!("unreadable Parquet: {e}")))?);
    }
    Ok((schema, out))
}

pub fn count_rows(path: &Path) -> Result<u64> {
    let (_, batches) = read_table(path)?;
    Ok(batches.iter().map(|b| b.num_rows() as u64).sum())
}

/// The rows of a record batch as cells (the inverse of `record_batch`).
pub fn cells_of(batch: &RecordBatch) -> Vec<Vec<Cell>> {
    use arrow::array::{Array, AsArray};
    use arrow::datatypes::{Float64Type, Int32Type, Int64Type, TimestampMicrosecondType};
    let mut rows = vec![Vec::with_capacity(batch.num_columns()); batch.num_rows()];
    for col in batch.columns() {
        for (i, row) in rows.iter_mut().enumerate() {
            if col.is_null(i) {
                row.push(Cell::Null);
                continue;
            }
            row.push(match col.data_type() {
                DataType::Utf8 => Cell::Str(col.as_string::<i32>().value(i).to_string()),
                DataType::Int64 => Cell::I64(col.as_primitive::<Int64Type>().value(i)),
                DataType::Int32 => Cell::I32(col.as_primitive::<Int32Type>().value(i)),
                DataType::Float64 => Cell::F64(col.as_primitive::<Float64Type>().value(i)),
                DataType::Boolean => Cell::Bool(col.as_boolean().value(i)),
                DataType::Timestamp(TimeUnit::Microsecond, _) => {
                    Cell::Ts(col.as_primitive::<TimestampMicrosecondType>().value(i))
                }
                other => unreachable!("no cell for {other}"),
            });
        }
    }
    rows
}

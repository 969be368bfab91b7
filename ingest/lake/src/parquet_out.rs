//! Writes the Parquet projection of a batch: one file per table, rows in
//! event order (task, then log time), zstd, the explicit Arrow schema of
//! `magma_schemas::tables`, and fixed writer properties so equal batches give
//! equal bytes. Also the readers `lake check` and the tests use.

use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanBuilder, FixedSizeBinaryBuilder, Float64Builder, Int32Builder, Int64Builder, ListBuilder,
    RecordBatch, StringBuilder, TimestampMicrosecondBuilder,
};
use arrow::datatypes::{DataType, Schema, TimeUnit};
use magma_schemas::events::{EVENTS_VERSION, Event, EventKind};
use magma_schemas::tables::{Cell, RowSink, schema, write_row};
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
        // zstd level 1, not 3: each column chunk gets a fresh zstd context,
        // and level 1's smaller tables are cheaper to set up and fill (about
        // 5M fewer instructions on the campaign bench, of about 150M for
        // logging; files about 1% larger).
        .set_compression(Compression::ZSTD(ZstdLevel::try_new(1).expect("level")))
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
    Fixed(FixedSizeBinaryBuilder),
    Ids(ListBuilder<Int64Builder>),
}

impl Builder {
    fn new(ty: &DataType) -> Builder {
        match ty {
            DataType::Utf8 => Builder::Str(StringBuilder::new()),
            DataType::Int64 => Builder::I64(Int64Builder::new()),
            DataType::Int32 => Builder::I32(Int32Builder::new()),
            DataType::Float64 => Builder::F64(Float64Builder::new()),
            DataType::Boolean => Builder::Bool(BooleanBuilder::new()),
            DataType::Timestamp(TimeUnit::Microsecond, tz) => {
                Builder::Ts(TimestampMicrosecondBuilder::new().with_timezone_opt(tz.clone()))
            }
            DataType::FixedSizeBinary(width) => Builder::Fixed(FixedSizeBinaryBuilder::new(*width)),
            DataType::List(item) => Builder::Ids(ListBuilder::new(Int64Builder::new()).with_field(item.clone())),
            other => unreachable!("no builder for {other}"),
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
            Builder::Fixed(mut b) => Arc::new(b.finish()),
            Builder::Ids(mut b) => Arc::new(b.finish()),
        }
    }
}

/// The rows of one table being buffered: events are appended straight to
/// Arrow column builders through `tables::write_row`, so a buffered row
/// costs no allocation of its own.
pub struct TableBuilder {
    kind: EventKind,
    schema: Arc<Schema>,
    columns: Vec<Builder>,
    /// The column the next cell goes to.
    at: usize,
    rows: usize,
    /// Scratch for cells rendered as text (canonical JSON).
    text: Vec<u8>,
}

impl TableBuilder {
    pub fn new(kind: EventKind) -> TableBuilder {
        let schema = schema(kind);
        let columns = schema.fields().iter().map(|f| Builder::new(f.data_type())).collect();
        TableBuilder { kind, schema, columns, at: 0, rows: 0, text: Vec::new() }
    }

    /// Appends the row of `event`, which must be of this table's kind.
    pub fn push(&mut self, event: &Event, log_time: u64) {
        debug_assert_eq!(event.kind(), self.kind);
        self.at = 0;
        write_row(event, log_time, self);
        self.end_row();
    }

    /// Appends a row given as cells.
    pub fn push_cells(&mut self, cells: &[Cell]) {
        self.at = 0;
        for c in cells {
            match c {
                Cell::Str(s) => self.str(s),
                Cell::I64(x) => self.i64(*x),
                Cell::I32(x) => self.i32(*x),
                Cell::F64(x) => self.f64(*x),
                Cell::Bool(x) => self.bool(*x),
                Cell::Ts(x) => self.ts(*x),
                Cell::Bytes(x) => self.bytes(x),
                Cell::Ids(x) => {
                    let ids: Vec<u64> = x.iter().map(|&x| x as u64).collect();
                    self.ids(&ids)
                }
                Cell::Null => self.null(),
            }
        }
        self.end_row();
    }

    /// Closes the row just written: every column got exactly one cell.
    fn end_row(&mut self) {
        assert_eq!(
            self.at,
            self.columns.len(),
            "{} row has {} cells for {} columns",
            self.kind.table(),
            self.at,
            self.columns.len()
        );
        self.rows += 1;
    }

    pub fn kind(&self) -> EventKind {
        self.kind
    }

    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    pub fn finish(self) -> RecordBatch {
        let cols: Vec<ArrayRef> = self.columns.into_iter().map(Builder::finish).collect();
        RecordBatch::try_new(self.schema, cols).expect("columns match the schema")
    }

    /// The builder of the next cell.
    fn next(&mut self) -> &mut Builder {
        let at = self.at;
        self.at += 1;
        match self.columns.get_mut(at) {
            Some(b) => b,
            None => panic!("{} row has more cells than its {} columns", self.kind.table(), at),
        }
    }

    fn mismatch(&self, cell: &str) -> ! {
        let column = self.schema.field(self.at - 1).name();
        unreachable!("{cell} cell does not fit column {column} of {}", self.kind.table())
    }
}

impl RowSink for TableBuilder {
    fn str(&mut self, s: &str) {
        match self.next() {
            Builder::Str(b) => b.append_value(s),
            _ => self.mismatch("string"),
        }
    }
    fn null(&mut self) {
        match self.next() {
            Builder::Str(b) => b.append_null(),
            Builder::I64(b) => b.append_null(),
            Builder::I32(b) => b.append_null(),
            Builder::Bool(b) => b.append_null(),
            _ => self.mismatch("null"),
        }
    }
    fn i64(&mut self, x: i64) {
        match self.next() {
            Builder::I64(b) => b.append_value(x),
            _ => self.mismatch("i64"),
        }
    }
    fn i32(&mut self, x: i32) {
        match self.next() {
            Builder::I32(b) => b.append_value(x),
            _ => self.mismatch("i32"),
        }
    }
    fn f64(&mut self, x: f64) {
        match self.next() {
            Builder::F64(b) => b.append_value(x),
            _ => self.mismatch("f64"),
        }
    }
    fn bool(&mut self, x: bool) {
        match self.next() {
            Builder::Bool(b) => b.append_value(x),
            _ => self.mismatch("bool"),
        }
    }
    fn ts(&mut self, x: i64) {
        match self.next() {
            Builder::Ts(b) => b.append_value(x),
            _ => self.mismatch("timestamp"),
        }
    }
    fn bytes(&mut self, x: &[u8]) {
        match self.next() {
            Builder::Fixed(b) => b.append_value(x).expect("a digest as wide as its column"),
            _ => self.mismatch("bytes"),
        }
    }
    fn ids(&mut self, ids: &[u64]) {
        match self.next() {
            Builder::Ids(b) => {
                let v = b.values();
                for &x in ids {
                    v.append_value(x as i64);
                }
                b.append(true);
            }
            _ => self.mismatch("ids"),
        }
    }
    fn text(&mut self, write: impl FnOnce(&mut Vec<u8>)) {
        let mut text = std::mem::take(&mut self.text);
        text.clear();
        write(&mut text);
        self.str(std::str::from_utf8(&text).expect("cells are UTF-8"));
        self.text = text;
    }
}

/// Rows of one table, in the order they will be written.
pub fn record_batch(kind: EventKind, rows: &[Vec<Cell>]) -> RecordBatch {
    let mut t = TableBuilder::new(kind);
    for r in rows {
        t.push_cells(r);
    }
    t.finish()
}

/// Writes the rows of `table` to `path`, synced; returns the row count and
/// the byte offsets where each column chunk starts and ends (the bounds of
/// the segments a commit hashes).
pub fn write_table(path: &Path, table: TableBuilder) -> Result<(u64, Vec<u64>)> {
    let mut f = File::create(path).at(path)?;
    let n = table.len() as u64;
    let batch = table.finish();
    let mut w =
        ArrowWriter::try_new(&mut f, batch.schema(), Some(writer_properties())).map_err(|e| Error::corrupt(path, e))?;
    w.write(&batch).map_err(|e| Error::corrupt(path, e))?;
    let meta = w.close().map_err(|e| Error::corrupt(path, e))?;
    f.sync_all().at(path)?;
    let bounds = meta
        .row_groups()
        .iter()
        .flat_map(|rg| {
            rg.columns().iter().flat_map(|c| {
                let (start, len) = c.byte_range();
                [start, start + len]
            })
        })
        .collect();
    Ok((n, bounds))
}

/// Reads a whole Parquet file: its schema and all rows as record batches.
pub fn read_table(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
    // The parquet crate panics on some damaged metadata ("column start and
    // length should not be negative", found by the fuzzer): a panic while
    // decoding is the file's damage, reported as such.
    std::panic::catch_unwind(|| read_table_unguarded(path)).unwrap_or_else(|panic| {
        let why = panic
            .downcast_ref::<&str>()
            .map(|s| s.to_string())
            .or_else(|| panic.downcast_ref::<String>().cloned())
            .unwrap_or_else(|| "the decoder panicked".into());
        Err(Error::corrupt(path, format!("unreadable Parquet: {}", why.replace('\n', " "))))
    })
}

fn read_table_unguarded(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>)> {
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
                DataType::FixedSizeBinary(_) => Cell::Bytes(col.as_fixed_size_binary().value(i).to_vec()),
                DataType::List(_) => {
                    let ids = col.as_list::<i32>().value(i);
                    Cell::Ids(ids.as_primitive::<Int64Type>().values().to_vec())
                }
                other => unreachable!("no cell for {other}"),
            });
        }
    }
    rows
}

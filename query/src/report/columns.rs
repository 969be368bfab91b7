//! Reading query results column by column (large results: the per-edge
//! subtree success of every transition of a run), cast to the type wanted so
//! that a partition column or a narrower integer reads the same way.

use std::sync::Arc;

use arrow::array::{Array, ArrayRef, Float64Array, Int64Array, RecordBatch, StringArray};
use arrow::compute::cast;
use arrow::datatypes::DataType;

use crate::error::{Error, Result};

fn column(batch: &RecordBatch, name: &str, to: &DataType) -> Result<ArrayRef> {
    let c = batch.column_by_name(name).ok_or_else(|| Error::Query(format!("report: result has no column {name}")))?;
    if c.data_type() == to {
        Ok(Arc::clone(c))
    } else {
        cast(c, to).map_err(|e| Error::Query(format!("report: column {name}: {e}")))
    }
}

/// Column `name` as optional 64-bit integers.
pub fn ints(batch: &RecordBatch, name: &str) -> Result<Vec<Option<i64>>> {
    let c = column(batch, name, &DataType::Int64)?;
    let a = c.as_any().downcast_ref::<Int64Array>().expect("cast to Int64");
    Ok(a.iter().collect())
}

/// Column `name` as optional floats.
pub fn floats(batch: &RecordBatch, name: &str) -> Result<Vec<Option<f64>>> {
    let c = column(batch, name, &DataType::Float64)?;
    let a = c.as_any().downcast_ref::<Float64Array>().expect("cast to Float64");
    Ok(a.iter().collect())
}

/// Column `name` as optional strings.
pub fn strings(batch: &RecordBatch, name: &str) -> Result<Vec<Option<String>>> {
    let c = column(batch, name, &DataType::Utf8)?;
    let a = c.as_any().downcast_ref::<StringArray>().expect("cast to Utf8");
    Ok(a.iter().map(|s| s.map(str::to_string)).collect())
}

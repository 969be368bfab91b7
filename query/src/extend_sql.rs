//! `magma gen --extend --from-sql`: the nodes a query returns, which the
//! binary then re-executes as `--from-node` re-executes them
//! (`magma_collect::extend`; the glue is in `src/commands/collect.rs`,
//! above both crates). The query must return a `node` column, and a
//! `run` column when the lake holds more than one run (node ids repeat
//! across runs); every row must name a node of the run being extended. The
//! extension is named by the query's text and `B`, so the same call again
//! adds nothing, even though the branches it added may match the query.

use arrow::array::{Array, AsArray};
use arrow::datatypes::{DataType, Int64Type};

use crate::LakeSession;
use crate::error::{Error, Result};

/// The node ids of `run` that `sql` returns, in the order returned.
pub fn query_nodes(session: &LakeSession, sql: &str, run: &str) -> Result<Vec<u64>> {
    let (schema, batches) = session.query(sql, false)?;
    let names: Vec<&str> = schema.fields().iter().map(|f| f.name().as_str()).collect();
    let Some(node_col) = names.iter().position(|&n| n == "node") else {
        return Err(Error::Usage(format!(
            "the query returns no `node` column (its columns: {}); select the node ids AS node",
            names.join(", ")
        )));
    };
    let run_col = names.iter().position(|&n| n == "run");
    if run_col.is_none() {
        let runs = session.lake().runs()?;
        if runs.len() > 1 {
            return Err(Error::Usage(format!(
                "the query returns no `run` column and the lake holds {} runs ({}); node ids repeat across runs, so select `run` too",
                runs.len(),
                runs.join(", ")
            )));
        }
    }
    let mut out = Vec::new();
    let mut row = 0usize;
    let node_type = schema.field(node_col).data_type();
    if !node_type.is_integer() && *node_type != DataType::Null {
        return Err(Error::Usage(format!("the query's `node` column is {node_type}, not node ids (integers)")));
    }
    for b in &batches {
        let nodes = arrow::compute::cast(b.column(node_col), &DataType::Int64)
            .map_err(|e| Error::Usage(format!("the query's `node` column: {e}")))?;
        let nodes = nodes.as_primitive::<Int64Type>();
        let runs = match run_col {
            Some(c) => Some(
                arrow::compute::cast(b.column(c), &DataType::Utf8)
                    .map_err(|_| Error::Usage(format!("the query's `run` column is {}", b.column(c).data_type())))?,
            ),
            None => None,
        };
        for i in 0..b.num_rows() {
            if nodes.is_null(i) {
                return Err(Error::Usage(format!("row {row} of the query has no node (NULL)")));
            }
            let node = nodes.value(i);
            if let Some(runs) = &runs {
                let runs = runs.as_string::<i32>();
                let other = if runs.is_null(i) { None } else { Some(runs.value(i)) };
                if other != Some(run) {
                    return Err(Error::Usage(format!(
                        "the query returned node {node} of run {}, not of --run {run:?}",
                        other.map_or("NULL".to_string(), |r| format!("{r:?}"))
                    )));
                }
            }
            let node = u64::try_from(node)
                .map_err(|_| Error::Usage(format!("row {row} of the query: {node} is not a node id")))?;
            out.push(node);
            row += 1;
        }
    }
    if out.is_empty() {
        return Err(Error::Usage("the query returned no rows: nothing to extend".into()));
    }
    Ok(out)
}

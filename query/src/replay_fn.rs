//! Replay inside SQL: `replay_state(run, node)`, the state as JSON text
//! (exactly what `magma replay state --json` prints), and
//! `replay_hash(run, node)`, the replayed state hash. Both rebuild states
//! from the log with `magma_lake::lake_replay`: a batch's rows are grouped
//! by task, each task's events are read once and its nodes replayed by one
//! `TaskReplay` (each from the deepest state already rebuilt on its path),
//! and tasks run in parallel on rayon's pool. A NULL argument gives NULL.

use std::hash::{Hash, Hasher};
use std::sync::Arc;

use arrow::array::{Array, ArrayRef, AsArray, StringBuilder};
use arrow::datatypes::{DataType, Int64Type};
use datafusion::error::{DataFusionError, Result};
use datafusion::logical_expr::{
    ColumnarValue, ScalarFunctionArgs, ScalarUDF, ScalarUDFImpl, Signature, TypeSignature, Volatility,
};
use datafusion::prelude::SessionContext;
use magma_lake::Lake;
use magma_lake::lake_replay::replay_each;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Kind {
    State,
    Hash,
}

#[derive(Debug)]
struct ReplayFn {
    kind: Kind,
    lake: Lake,
    signature: Signature,
}

impl PartialEq for ReplayFn {
    fn eq(&self, other: &Self) -> bool {
        self.kind == other.kind && self.lake.root() == other.lake.root()
    }
}

impl Eq for ReplayFn {}

impl Hash for ReplayFn {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.kind.hash(state);
        self.lake.root().hash(state);
    }
}

/// Registers `replay_state` and `replay_hash` over `lake` in `ctx`.
pub fn register(ctx: &SessionContext, lake: &Lake) {
    for kind in [Kind::State, Kind::Hash] {
        // Stable, not immutable: the same arguments give the same answer
        // within a query, but a call is never folded at planning, which
        // would read the log before the query runs.
        let signature = Signature::new(TypeSignature::UserDefined, Volatility::Stable);
        ctx.register_udf(ScalarUDF::new_from_impl(ReplayFn { kind, lake: lake.clone(), signature }));
    }
}

fn is_text(t: &DataType) -> bool {
    match t {
        DataType::Utf8 | DataType::LargeUtf8 | DataType::Utf8View | DataType::Null => true,
        DataType::Dictionary(_, v) => is_text(v),
        _ => false,
    }
}

impl ScalarUDFImpl for ReplayFn {
    fn name(&self) -> &str {
        match self.kind {
            Kind::State => "replay_state",
            Kind::Hash => "replay_hash",
        }
    }

    fn signature(&self) -> &Signature {
        &self.signature
    }

    fn coerce_types(&self, arg_types: &[DataType]) -> Result<Vec<DataType>> {
        match arg_types {
            [run, node] if is_text(run) && (node.is_integer() || *node == DataType::Null) => {
                Ok(vec![DataType::Utf8, DataType::Int64])
            }
            _ => Err(DataFusionError::Plan(format!(
                "{}(run, node) takes a run name and a node id, not ({})",
                self.name(),
                arg_types.iter().map(|t| t.to_string()).collect::<Vec<_>>().join(", ")
            ))),
        }
    }

    fn return_type(&self, _arg_types: &[DataType]) -> Result<DataType> {
        Ok(DataType::Utf8)
    }

    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let n = args.number_rows;
        // The arguments are coerced to these types; the casts are no-ops then.
        let runs = arrow::compute::cast(&args.args[0].to_array(n)?, &DataType::Utf8)?;
        let nodes = arrow::compute::cast(&args.args[1].to_array(n)?, &DataType::Int64)?;
        let (runs, nodes) = (runs.as_string::<i32>(), nodes.as_primitive::<Int64Type>());
        let mut rows = Vec::with_capacity(n);
        let mut wanted = Vec::with_capacity(n);
        for i in 0..n {
            if runs.is_null(i) || nodes.is_null(i) {
                continue;
            }
            let node = nodes.value(i);
            let node = u64::try_from(node)
                .map_err(|_| DataFusionError::Execution(format!("{}: {node} is not a node id", self.name())))?;
            rows.push(i);
            wanted.push((runs.value(i), node));
        }
        // The lake layer's error as itself, so its kind (a damaged log is
        // data, not SQL) reaches the caller.
        let fail = |e: magma_lake::Error| DataFusionError::External(Box::new(e));
        let values = match self.kind {
            Kind::State => replay_each(
                &self.lake,
                &wanted,
                |r| r,
                |r, node| {
                    let s = r.state(node)?;
                    if s.replayed_hash != s.node.state_hash {
                        return Err(magma_lake::Error::corrupt(
                            &r.log().path,
                            format!(
                                "node {node}: replayed hash {} differs from the logged {}",
                                s.replayed_hash, s.node.state_hash
                            ),
                        ));
                    }
                    Ok(serde_json::to_string_pretty(&s.to_json()).expect("a state is JSON"))
                },
            ),
            Kind::Hash => replay_each(&self.lake, &wanted, |r| r.worlds_only(), |r, node| r.hash(node)),
        }
        .map_err(fail)?;
        let mut out = StringBuilder::with_capacity(n, values.iter().map(String::len).sum());
        let mut next = rows.iter().copied().zip(&values).peekable();
        for i in 0..n {
            match next.peek() {
                Some(&(row, v)) if row == i => {
                    out.append_value(v);
                    next.next();
                }
                _ => out.append_null(),
            }
        }
        Ok(ColumnarValue::Array(Arc::new(out.finish()) as ArrayRef))
    }
}

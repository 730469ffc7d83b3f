//! Making a query stop promptly once it is cancelled or past its deadline.
//!
//! Aborting a tokio task only takes effect when the task next yields. DataFusion yields at its
//! leaves (each scan batch spends tokio's cooperative budget), but an operator that makes many
//! batches out of few — a cross or nested-loop join makes `left rows × batch` rows from one
//! right batch, an unnest many rows from one list — can run for seconds between two polls of
//! its input, and measurably kept a core busy after its query's 408. [`guard`] puts a
//! [`CancelExec`] above every such operator: each batch it passes on first checks the query's
//! cancel flag and deadline (failing the stream at once) and spends cooperative budget (so the
//! task yields and an abort lands).
//!
//! A join with a filter can also spend seconds inside *one* poll: a nested-loop join evaluates
//! its filter once per build row against a probe batch and, when the filter rejects most pairs
//! (`a.value < b.value` on the wrong side), buffers nothing to emit for `build rows × batch`
//! comparisons — measured at 25 s of CPU after a 2 s query's 408. [`guard`] therefore also wraps
//! every join filter in a [`CancelCheckExpr`], which checks the same flag and deadline before
//! each evaluation (one atomic load and a clock read per probe batch and build row).

use std::fmt;
use std::hash::{Hash, Hasher};
use std::sync::Arc;

use datafusion::arrow::datatypes::{DataType, FieldRef, Schema};
use datafusion::arrow::record_batch::RecordBatch;
use datafusion::logical_expr::ColumnarValue;
use datafusion::physical_plan::joins::utils::JoinFilter;
use datafusion::physical_plan::joins::{
    HashJoinExec, HashJoinExecBuilder, NestedLoopJoinExec, NestedLoopJoinExecBuilder,
};

use datafusion::common::tree_node::{Transformed, TreeNode, TreeNodeRecursion};
use datafusion::common::Result;
use datafusion::execution::{SendableRecordBatchStream, TaskContext};
use datafusion::physical_expr::PhysicalExpr;
use datafusion::physical_plan::coop::make_cooperative;
use datafusion::physical_plan::stream::RecordBatchStreamAdapter;
use datafusion::physical_plan::{DisplayAs, DisplayFormatType, ExecutionPlan, PlanProperties};
use futures::StreamExt;

use super::caps::Caps;

/// Operators whose output is not paced by their input.
const AMPLIFYING: &[&str] = &[
    "CrossJoinExec",
    "NestedLoopJoinExec",
    "HashJoinExec",
    "SortMergeJoinExec",
    "SymmetricHashJoinExec",
    "PiecewiseMergeJoinExec",
    "UnnestExec",
    "RecursiveQueryExec",
    "WindowAggExec",
    "BoundedWindowAggExec",
];

/// Passes its input through, checking for cancellation before every batch.
#[derive(Debug)]
pub struct CancelExec {
    input: Arc<dyn ExecutionPlan>,
    caps: Arc<Caps>,
}

impl DisplayAs for CancelExec {
    fn fmt_as(&self, _t: DisplayFormatType, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "CancelExec")
    }
}

impl ExecutionPlan for CancelExec {
    fn name(&self) -> &str {
        "CancelExec"
    }

    fn properties(&self) -> &Arc<PlanProperties> {
        self.input.properties()
    }

    fn maintains_input_order(&self) -> Vec<bool> {
        vec![true]
    }

    fn children(&self) -> Vec<&Arc<dyn ExecutionPlan>> {
        vec![&self.input]
    }

    fn apply_expressions(
        &self,
        _f: &mut dyn FnMut(&Arc<dyn PhysicalExpr>) -> Result<TreeNodeRecursion>,
    ) -> Result<TreeNodeRecursion> {
        Ok(TreeNodeRecursion::Continue)
    }

    fn with_new_children(
        self: Arc<Self>,
        mut children: Vec<Arc<dyn ExecutionPlan>>,
    ) -> Result<Arc<dyn ExecutionPlan>> {
        Ok(Arc::new(CancelExec {
            input: children.swap_remove(0),
            caps: self.caps.clone(),
        }))
    }

    fn execute(
        &self,
        partition: usize,
        context: Arc<TaskContext>,
    ) -> Result<SendableRecordBatchStream> {
        let input = self.input.execute(partition, context)?;
        let schema = input.schema();
        let caps = self.caps.clone();
        let checked = input.map(move |b| {
            caps.check_cancelled()?;
            b
        });
        Ok(make_cooperative(Box::pin(RecordBatchStreamAdapter::new(
            schema, checked,
        ))))
    }
}

/// A join filter that first checks whether its query was cancelled or is past its deadline.
#[derive(Debug)]
pub struct CancelCheckExpr {
    inner: Arc<dyn PhysicalExpr>,
    caps: Arc<Caps>,
}

impl PartialEq for CancelCheckExpr {
    fn eq(&self, other: &Self) -> bool {
        self.inner.eq(&other.inner) && Arc::ptr_eq(&self.caps, &other.caps)
    }
}

impl Eq for CancelCheckExpr {}

impl Hash for CancelCheckExpr {
    fn hash<H: Hasher>(&self, state: &mut H) {
        self.inner.hash(state);
    }
}

impl fmt::Display for CancelCheckExpr {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.inner)
    }
}

impl PhysicalExpr for CancelCheckExpr {
    fn data_type(&self, input_schema: &Schema) -> Result<DataType> {
        self.inner.data_type(input_schema)
    }

    fn nullable(&self, input_schema: &Schema) -> Result<bool> {
        self.inner.nullable(input_schema)
    }

    fn return_field(&self, input_schema: &Schema) -> Result<FieldRef> {
        self.inner.return_field(input_schema)
    }

    fn evaluate(&self, batch: &RecordBatch) -> Result<ColumnarValue> {
        self.caps.check_cancelled()?;
        self.inner.evaluate(batch)
    }

    fn children(&self) -> Vec<&Arc<dyn PhysicalExpr>> {
        vec![&self.inner]
    }

    fn with_new_children(
        self: Arc<Self>,
        mut children: Vec<Arc<dyn PhysicalExpr>>,
    ) -> Result<Arc<dyn PhysicalExpr>> {
        Ok(Arc::new(CancelCheckExpr {
            inner: children.swap_remove(0),
            caps: self.caps.clone(),
        }))
    }

    fn fmt_sql(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.inner.fmt_sql(f)
    }
}

fn checked_filter(filter: Option<&JoinFilter>, caps: &Arc<Caps>) -> Option<JoinFilter> {
    filter.map(|f| {
        JoinFilter::new(
            Arc::new(CancelCheckExpr {
                inner: f.expression().clone(),
                caps: caps.clone(),
            }),
            f.column_indices().to_vec(),
            f.schema().clone(),
        )
    })
}

/// `p` with its join filter (if it has one) wrapped in a [`CancelCheckExpr`].
fn check_join_filter(
    p: Arc<dyn ExecutionPlan>,
    caps: &Arc<Caps>,
) -> Result<Arc<dyn ExecutionPlan>> {
    if let Some(j) = p.downcast_ref::<NestedLoopJoinExec>() {
        if j.filter().is_some() {
            let rebuilt = NestedLoopJoinExecBuilder::from(j)
                .with_filter(checked_filter(j.filter(), caps))
                .build()?;
            return Ok(Arc::new(rebuilt));
        }
    }
    if let Some(j) = p.downcast_ref::<HashJoinExec>() {
        if j.filter().is_some() {
            let rebuilt: HashJoinExecBuilder = j.builder();
            return rebuilt
                .with_filter(checked_filter(j.filter(), caps))
                .build_exec();
        }
    }
    Ok(p)
}

/// `plan` with a [`CancelExec`] above each amplifying operator and above the root, and every
/// join filter checking for cancellation.
pub fn guard(plan: Arc<dyn ExecutionPlan>, caps: &Arc<Caps>) -> Result<Arc<dyn ExecutionPlan>> {
    let wrapped = plan
        .transform_up(|p| {
            if AMPLIFYING.contains(&p.name()) {
                let p = check_join_filter(p, caps)?;
                Ok(Transformed::yes(Arc::new(CancelExec {
                    input: p,
                    caps: caps.clone(),
                })
                    as Arc<dyn ExecutionPlan>))
            } else {
                Ok(Transformed::no(p))
            }
        })?
        .data;
    Ok(Arc::new(CancelExec {
        input: wrapped,
        caps: caps.clone(),
    }))
}

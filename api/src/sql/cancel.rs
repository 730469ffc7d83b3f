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

use std::fmt;
use std::sync::Arc;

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

/// `plan` with a [`CancelExec`] above each amplifying operator and above the root.
pub fn guard(plan: Arc<dyn ExecutionPlan>, caps: &Arc<Caps>) -> Result<Arc<dyn ExecutionPlan>> {
    let wrapped = plan
        .transform_up(|p| {
            if AMPLIFYING.contains(&p.name()) {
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

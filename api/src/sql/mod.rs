//! Read-only SQL over the store, bounded. A query is parsed with DataFusion's SQL parser and
//! must be a single `SELECT`/`WITH` query whose relations are the store's tables (or its own
//! CTEs), whose only table functions are pure generators and whose literals are small;
//! DataFusion then plans it again with DDL, DML and statements disabled.
//!
//! Each query gets its own DataFusion session: a memory pool of `--sql-memory-mb` (operators
//! that can spill, spill to at most `--sql-spill-mb` of temporary files; those that cannot fail
//! with a 422), small batches, and capped versions of the functions that can build huge values
//! ([`caps`]). The result is encoded while it streams under a row cap and a byte cap
//! ([`encode`]). The caller runs [`execute`] on the SQL runtime (its own threads) inside the time
//! limit, which therefore covers parse, plan, execution and encoding.

mod cancel;
mod caps;
mod encode;

use std::collections::HashSet;
use std::num::NonZeroUsize;
use std::ops::ControlFlow;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::datatypes::DataType;
use datafusion::error::DataFusionError;
use datafusion::execution::context::SQLOptions;
use datafusion::execution::disk_manager::{DiskManagerBuilder, DiskManagerMode};
use datafusion::execution::memory_pool::{FairSpillPool, TrackConsumersPool};
use datafusion::execution::runtime_env::RuntimeEnvBuilder;
use datafusion::execution::SessionStateBuilder;
use datafusion::physical_plan::ExecutionPlan;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion::sql::sqlparser::ast::{
    ObjectName, ObjectNamePart, Query, SetExpr, Statement, TableFactor, ValueWithSpan, Visit,
    Visitor,
};
use datafusion::sql::sqlparser::dialect::GenericDialect;
use datafusion::sql::sqlparser::parser::Parser;
use futures::StreamExt;

pub use caps::Caps;
pub use encode::{Encoder, Format, ARROW_STREAM_MIME};

use crate::error::ApiError;
use crate::store;

/// Table functions that generate rows and read nothing.
const ALLOWED_TABLE_FUNCTIONS: [&str; 2] = ["generate_series", "range"];

struct Check {
    ctes: HashSet<String>,
    relations: Vec<String>,
    error: Option<String>,
    literal_error: Option<String>,
}

fn last_ident(name: &ObjectName) -> Option<String> {
    match name.0.last()? {
        ObjectNamePart::Identifier(id) => Some(if id.quote_style.is_some() {
            id.value.clone()
        } else {
            id.value.to_lowercase()
        }),
        _ => None,
    }
}

/// The longest literal under a node.
struct LongestLiteral(usize);

impl Visitor for LongestLiteral {
    type Break = ();
    fn pre_visit_value(&mut self, v: &ValueWithSpan) -> ControlFlow<()> {
        self.0 = self.0.max(v.value.to_string().len());
        ControlFlow::Continue(())
    }
}

impl Visitor for Check {
    type Break = ();

    fn pre_visit_expr(&mut self, e: &datafusion::sql::sqlparser::ast::Expr) -> ControlFlow<()> {
        // A window function's constants are copied to every row of its partition.
        if let datafusion::sql::sqlparser::ast::Expr::Function(f) = e {
            if f.over.is_some() {
                let mut longest = LongestLiteral(0);
                let _ = f.args.visit(&mut longest);
                if longest.0 > MAX_WINDOW_LITERAL_BYTES + 2 {
                    self.literal_error = Some(format!(
                        "a constant of {} in window function {}(…) would be copied to every row \
                         of the partition; constants there may be at most {}",
                        caps::human(longest.0 as u128),
                        f.name,
                        caps::human(MAX_WINDOW_LITERAL_BYTES as u128)
                    ));
                    return ControlFlow::Break(());
                }
            }
        }
        ControlFlow::Continue(())
    }

    fn pre_visit_value(&mut self, v: &ValueWithSpan) -> ControlFlow<()> {
        let len = v.value.to_string().len();
        if len > MAX_LITERAL_BYTES + 2 {
            self.literal_error = Some(format!(
                "a literal of {} is too large; literals may be at most {} (they are repeated \
                 for every row)",
                caps::human(len as u128),
                caps::human(MAX_LITERAL_BYTES as u128)
            ));
            return ControlFlow::Break(());
        }
        ControlFlow::Continue(())
    }

    fn pre_visit_query(&mut self, q: &Query) -> ControlFlow<()> {
        if let Some(with) = &q.with {
            for cte in &with.cte_tables {
                self.ctes.insert(cte.alias.name.value.to_lowercase());
                self.ctes.insert(cte.alias.name.value.clone());
            }
        }
        if let SetExpr::Select(s) = q.body.as_ref() {
            if s.into.is_some() {
                self.error = Some("SELECT … INTO creates a table; only reads are allowed".into());
                return ControlFlow::Break(());
            }
        }
        ControlFlow::Continue(())
    }

    fn pre_visit_table_factor(&mut self, t: &TableFactor) -> ControlFlow<()> {
        match t {
            TableFactor::Table { name, args, .. } => {
                let Some(n) = last_ident(name) else {
                    self.error = Some(format!("unsupported table name {name}"));
                    return ControlFlow::Break(());
                };
                if args.is_some() {
                    if name.0.len() != 1 || !ALLOWED_TABLE_FUNCTIONS.contains(&n.as_str()) {
                        self.error = Some(format!(
                            "table function {name}(…) is not allowed; only {} are",
                            ALLOWED_TABLE_FUNCTIONS.join(", ")
                        ));
                        return ControlFlow::Break(());
                    }
                } else if name.0.len() != 1 {
                    self.error = Some(format!(
                        "qualified table name {name} is not allowed; use the store's tables"
                    ));
                    return ControlFlow::Break(());
                } else {
                    self.relations.push(n);
                }
                ControlFlow::Continue(())
            }
            TableFactor::Function { name, .. } => {
                self.error = Some(format!("table function {name}(…) is not allowed"));
                ControlFlow::Break(())
            }
            TableFactor::TableFunction { .. } => {
                self.error = Some("TABLE(…) functions are not allowed".into());
                ControlFlow::Break(())
            }
            _ => ControlFlow::Continue(()),
        }
    }
}

/// Checks that `sql` is one read-only query over `tables`; returns a 403 error saying why not.
pub fn check_read_only(sql: &str, tables: &[String]) -> Result<(), ApiError> {
    let stmts = Parser::parse_sql(&GenericDialect {}, sql)
        .map_err(|e| ApiError::Sql(format!("SQL parse error: {e}")))?;
    let stmt = match stmts.as_slice() {
        [] => return Err(ApiError::bad("the query is empty")),
        [s] => s,
        _ => {
            return Err(ApiError::ForbiddenSql(format!(
                "exactly one statement is allowed, found {}",
                stmts.len()
            )))
        }
    };
    if !matches!(stmt, Statement::Query(_)) {
        let kind = stmt.to_string();
        let kind = kind
            .split_whitespace()
            .take(2)
            .collect::<Vec<_>>()
            .join(" ");
        return Err(ApiError::ForbiddenSql(format!(
            "only a read-only SELECT or WITH query is allowed, not `{kind} …`"
        )));
    }
    let mut check = Check {
        ctes: HashSet::new(),
        relations: Vec::new(),
        error: None,
        literal_error: None,
    };
    let _ = stmt.visit(&mut check);
    if let Some(e) = check.error {
        return Err(ApiError::ForbiddenSql(e));
    }
    if let Some(e) = check.literal_error {
        return Err(ApiError::ValueTooLarge(e));
    }
    for r in &check.relations {
        if !check.ctes.contains(r) && !tables.iter().any(|t| t == r) {
            return Err(ApiError::Sql(format!(
                "unknown table '{r}'; the store has: [{}]",
                tables.join(", ")
            )));
        }
    }
    Ok(())
}

/// How one query is bounded (`--sql-*` flags).
#[derive(Clone, Debug)]
pub struct SqlLimits {
    pub row_limit: usize,
    /// For the message of a query that stopped itself at its deadline.
    pub timeout: std::time::Duration,
    /// Working memory of one query (DataFusion's memory pool).
    pub memory_bytes: usize,
    /// Spill files of one query (0: no spilling).
    pub spill_bytes: u64,
    /// Where spill files go (`None`: the system's temporary folder).
    pub spill_dir: Option<PathBuf>,
    /// Largest encoded result.
    pub max_bytes: usize,
    /// Rows per batch inside DataFusion (what an operator's output batch holds at most).
    pub batch_rows: usize,
    /// Partitions a query is split into (= the SQL runtime's threads).
    pub partitions: usize,
}

impl SqlLimits {
    /// The limits `mcrl serve` was configured with.
    pub fn of(cfg: &crate::ServeConfig) -> Self {
        Self {
            row_limit: cfg.sql_row_limit,
            timeout: cfg.sql_timeout,
            memory_bytes: cfg.sql_memory_bytes,
            spill_bytes: cfg.sql_spill_bytes,
            spill_dir: cfg.sql_spill_dir.clone(),
            max_bytes: cfg.sql_max_bytes,
            batch_rows: cfg.sql_batch_rows,
            partitions: cfg.sql_threads,
        }
    }
}

/// Largest string or byte literal in a query: a literal is repeated for every row of a batch.
pub const MAX_LITERAL_BYTES: usize = 64 * 1024;

/// Total output of one function call (one batch) may be at most this many value caps.
pub const CALL_VALUES: usize = 256;

fn df_err(e: DataFusionError, lim: &SqlLimits) -> ApiError {
    if let Some(c) = caps::cap_error(&e) {
        return match c {
            caps::CapError::Cancelled => ApiError::SqlTimeout(lim.timeout),
            other => ApiError::ValueTooLarge(other.to_string()),
        };
    }
    if exhausted(&e) {
        return ApiError::SqlMemory {
            limit: lim.memory_bytes,
            detail: e.find_root().to_string(),
        };
    }
    match e.find_root() {
        DataFusionError::IoError(_) | DataFusionError::ObjectStore(_) => {
            ApiError::Unavailable(format!("store read failed: {e}"))
        }
        _ => ApiError::Sql(e.to_string()),
    }
}

/// Whether the pool (or the spill space) said no, however deep in the error that is.
fn exhausted(e: &DataFusionError) -> bool {
    if e.iter()
        .any(|x| matches!(x, DataFusionError::ResourcesExhausted(_)))
    {
        return true;
    }
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = cur {
        if let Some(DataFusionError::ResourcesExhausted(_)) = err.downcast_ref::<DataFusionError>()
        {
            return true;
        }
        cur = err.source();
    }
    // Errors that crossed a thread or an Arrow boundary keep only their text.
    e.to_string().contains("Resources exhausted")
}

/// An encoded result.
pub struct Encoded {
    pub mime: &'static str,
    pub body: Vec<u8>,
    pub rows: usize,
}

/// A session for one query: its own memory pool and spill space, the store's tables, and the
/// growing functions replaced by capped ones.
async fn session(
    root: &Path,
    lim: &SqlLimits,
    caps: &Arc<Caps>,
) -> Result<(SessionContext, Vec<String>), ApiError> {
    let pool = TrackConsumersPool::new(
        FairSpillPool::new(lim.memory_bytes),
        NonZeroUsize::new(3).unwrap_or(NonZeroUsize::MIN),
    );
    let disk = if lim.spill_bytes == 0 {
        DiskManagerBuilder::default().with_mode(DiskManagerMode::Disabled)
    } else {
        let mode = match &lim.spill_dir {
            Some(d) => DiskManagerMode::Directories(vec![d.clone()]),
            None => DiskManagerMode::OsTmpDirectory,
        };
        DiskManagerBuilder::default()
            .with_mode(mode)
            .with_max_temp_directory_size(lim.spill_bytes)
    };
    let runtime = RuntimeEnvBuilder::new()
        .with_memory_pool(Arc::new(pool))
        .with_disk_manager_builder(disk)
        .build_arc()
        .map_err(|e| ApiError::Internal(format!("SQL runtime: {e}")))?;
    let config = SessionConfig::new()
        .with_target_partitions(lim.partitions.max(1))
        .with_batch_size(lim.batch_rows.max(1))
        .with_information_schema(false);
    let mut builder = SessionStateBuilder::new()
        .with_config(config)
        .with_runtime_env(runtime)
        .with_default_features();
    let mut functions = builder.scalar_functions().take().unwrap_or_default();
    let mut aggregates = builder.aggregate_functions().take().unwrap_or_default();
    let planner = caps::install(&mut functions, &mut aggregates, caps);
    *builder.scalar_functions() = Some(functions);
    *builder.aggregate_functions() = Some(aggregates);
    builder
        .expr_planners()
        .get_or_insert_with(Vec::new)
        .insert(0, planner);
    let ctx = SessionContext::new_with_state(builder.build());
    let tables = store::register_tables(&ctx, root).await?;
    Ok((ctx, tables))
}

/// Largest constant in the arguments of a window function.
pub const MAX_WINDOW_LITERAL_BYTES: usize = 1024;

/// A window function writes one value per row of its partition, and a partition can be the
/// whole table: a value repeated across it (`first_value(x) OVER ()`, a running `array_agg`,
/// a large constant) is not bounded by the partition's input. So window functions may return
/// variable-size values (strings, binary, lists) only when each row's value is another row's
/// (`lag`, `lead`), and their constants must be small.
fn check_windows(plan: &Arc<dyn ExecutionPlan>) -> Result<(), ApiError> {
    use datafusion::physical_expr::expressions::Literal;
    use datafusion::physical_plan::windows::{BoundedWindowAggExec, WindowAggExec};
    let exprs = if let Some(w) = plan.downcast_ref::<WindowAggExec>() {
        w.window_expr()
    } else if let Some(w) = plan.downcast_ref::<BoundedWindowAggExec>() {
        w.window_expr()
    } else {
        &[]
    };
    for e in exprs {
        let name = e.name().to_string();
        let function = name.split('(').next().unwrap_or("").trim().to_lowercase();
        let variable = e.field().map(|f| {
            !f.data_type().is_primitive()
                && !matches!(
                    f.data_type(),
                    DataType::Boolean | DataType::Null | DataType::Decimal128(_, _)
                )
        });
        if variable.unwrap_or(true) && !matches!(function.as_str(), "lag" | "lead") {
            return Err(ApiError::ForbiddenSql(format!(
                "window function {function}(…) returns strings, binary or lists: a window writes \
                 its value into every row of the partition, so only lag and lead may return \
                 such values; return a number or a timestamp, or use GROUP BY and a join"
            )));
        }
        for a in e.expressions() {
            if let Some(l) = a.downcast_ref::<Literal>() {
                let bytes = caps::scalar_bytes(l.value());
                if bytes > MAX_WINDOW_LITERAL_BYTES as u128 {
                    return Err(ApiError::ValueTooLarge(format!(
                        "a constant of {} in window function {function}(…) would be copied to \
                         every row of the partition; constants there may be at most {}",
                        caps::human(bytes),
                        caps::human(MAX_WINDOW_LITERAL_BYTES as u128)
                    )));
                }
            }
        }
    }
    for c in plan.children() {
        check_windows(c)?;
    }
    Ok(())
}

/// A failure of [`execute_inner`]: already an API error, or DataFusion's, which
/// [`execute`] turns into one (naming the store's damaged files when it failed reading).
enum ExecError {
    Api(ApiError),
    Df(DataFusionError),
}

impl From<ApiError> for ExecError {
    fn from(e: ApiError) -> Self {
        ExecError::Api(e)
    }
}

/// Runs a query against the store at `root` and encodes its result: parse, check, plan,
/// execute and encode all happen here (the caller puts the time limit around all of it).
/// A query that fails reading a damaged file is a store error that names it.
pub async fn execute(
    root: PathBuf,
    sql: String,
    format: Format,
    lim: SqlLimits,
    caps: Arc<Caps>,
) -> Result<Encoded, ApiError> {
    match execute_inner(&root, sql, format, &lim, &caps).await {
        Ok(encoded) => Ok(encoded),
        Err(ExecError::Api(e)) => Err(e),
        Err(ExecError::Df(e)) => {
            let read = mcrl_sql::is_read_error(&e);
            let api = df_err(e, &lim);
            if read && matches!(api, ApiError::Sql(_) | ApiError::Unavailable(_)) {
                let store = mcrl_store::Store::at(&root);
                if let Some(note) = mcrl_sql::damaged_files_note(&store).await {
                    return Err(ApiError::Store(format!("{api}; {note}")));
                }
            }
            Err(api)
        }
    }
}

async fn execute_inner(
    root: &Path,
    sql: String,
    format: Format,
    lim: &SqlLimits,
    caps: &Arc<Caps>,
) -> Result<Encoded, ExecError> {
    let (ctx, tables) = session(root, lim, caps).await?;
    check_read_only(&sql, &tables)?;
    let opts = SQLOptions::new()
        .with_allow_ddl(false)
        .with_allow_dml(false)
        .with_allow_statements(false);
    let df = ctx
        .sql_with_options(&sql, opts)
        .await
        .map_err(ExecError::Df)?;
    let schema = Arc::new(df.schema().as_arrow().clone());
    let df = df
        .limit(0, Some(lim.row_limit + 1))
        .map_err(ExecError::Df)?;
    let task = Arc::new(df.task_ctx());
    let plan = df.create_physical_plan().await.map_err(ExecError::Df)?;
    check_windows(&plan)?;
    let plan = cancel::guard(plan, caps).map_err(ExecError::Df)?;
    let mut stream =
        datafusion::physical_plan::execute_stream(plan, task).map_err(ExecError::Df)?;
    let mut enc = Encoder::new(format, &schema, lim.max_bytes)?;
    let mut rows = 0usize;
    while let Some(batch) = stream.next().await {
        let batch = batch.map_err(ExecError::Df)?;
        if rows + batch.num_rows() > lim.row_limit {
            return Err(ApiError::RowLimit(lim.row_limit).into());
        }
        enc.write(&batch, rows).await?;
        rows += batch.num_rows();
    }
    let body = enc.finish(rows)?;
    Ok(Encoded {
        mime: match format {
            Format::Json => "application/json",
            Format::Arrow => ARROW_STREAM_MIME,
        },
        body,
        rows,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tables() -> Vec<String> {
        ["triplets", "embeddings", "logs", "frames"]
            .map(String::from)
            .to_vec()
    }

    #[test]
    fn allows_reads() {
        for q in [
            "SELECT * FROM triplets LIMIT 3",
            "select count(*) from TRIPLETS where split = 'test'",
            "WITH t AS (SELECT log_id FROM triplets) SELECT * FROM t",
            "SELECT * FROM triplets a JOIN embeddings b USING (triplet_id)",
            "SELECT * FROM generate_series(1, 3)",
            "SELECT 1",
            "SELECT * FROM (SELECT * FROM logs) x",
        ] {
            assert!(check_read_only(q, &tables()).is_ok(), "{q}");
        }
    }

    #[test]
    fn rejects_writes_and_paths() {
        for q in [
            "DROP TABLE triplets",
            "CREATE TABLE x AS SELECT 1",
            "CREATE EXTERNAL TABLE x STORED AS PARQUET LOCATION '/etc'",
            "INSERT INTO triplets VALUES (1)",
            "DELETE FROM triplets",
            "COPY (SELECT 1) TO '/tmp/x.csv'",
            "SET datafusion.execution.batch_size = 1",
            "SELECT 1; SELECT 2",
            "SELECT * FROM read_parquet('/etc/passwd')",
            "SELECT * FROM '/etc/passwd'",
            "SELECT * FROM information_schema.tables",
            "SELECT 1 INTO newtable",
            "EXPLAIN SELECT 1",
        ] {
            let e = check_read_only(q, &tables()).unwrap_err();
            assert!(
                matches!(e, ApiError::ForbiddenSql(_) | ApiError::Sql(_)),
                "{q}: {e:?}"
            );
        }
        assert!(matches!(
            check_read_only("SELECT * FROM nope", &tables()),
            Err(ApiError::Sql(_))
        ));
    }
}

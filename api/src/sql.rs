//! Read-only SQL over the store. A query is parsed with DataFusion's SQL parser and must be a
//! single `SELECT`/`WITH` query whose relations are the store's tables (or its own CTEs) and
//! whose only table functions are pure generators; DataFusion then plans it again with DDL,
//! DML and statements disabled. Results are capped at a row limit and a time limit, and come
//! back as JSON or Arrow IPC (stream format).

use std::collections::HashSet;
use std::ops::ControlFlow;
use std::path::Path;
use std::sync::Arc;
use std::time::Duration;

use arrow::array::RecordBatch;
use arrow::datatypes::Schema;
use datafusion::error::DataFusionError;
use datafusion::execution::context::SQLOptions;
use datafusion::prelude::{SessionConfig, SessionContext};
use datafusion::sql::sqlparser::ast::{
    ObjectName, ObjectNamePart, Query, SetExpr, Statement, TableFactor, Visit, Visitor,
};
use datafusion::sql::sqlparser::dialect::GenericDialect;
use datafusion::sql::sqlparser::parser::Parser;

use crate::error::ApiError;
use crate::store;

/// Table functions that generate rows and read nothing.
const ALLOWED_TABLE_FUNCTIONS: [&str; 2] = ["generate_series", "range"];

/// Result encodings.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    Json,
    Arrow,
}

pub const ARROW_STREAM_MIME: &str = "application/vnd.apache.arrow.stream";

struct Check {
    ctes: HashSet<String>,
    relations: Vec<String>,
    error: Option<String>,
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

impl Visitor for Check {
    type Break = ();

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
    };
    let _ = stmt.visit(&mut check);
    if let Some(e) = check.error {
        return Err(ApiError::ForbiddenSql(e));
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

fn df_err(e: DataFusionError) -> ApiError {
    match e {
        DataFusionError::IoError(_) | DataFusionError::ObjectStore(_) => {
            ApiError::Unavailable(format!("store read failed: {e}"))
        }
        DataFusionError::ResourcesExhausted(_) => {
            ApiError::Sql(format!("the query needs too much memory: {e}"))
        }
        other => ApiError::Sql(other.to_string()),
    }
}

/// A query's result.
pub struct SqlResult {
    pub schema: Arc<Schema>,
    pub batches: Vec<RecordBatch>,
    pub rows: usize,
}

/// Runs a checked query against the store at `root`.
pub async fn run(
    root: &Path,
    sql: &str,
    row_limit: usize,
    time_limit: Duration,
) -> Result<SqlResult, ApiError> {
    let config = SessionConfig::new()
        .with_target_partitions(std::thread::available_parallelism().map_or(2, |n| n.get()))
        .with_information_schema(false);
    let ctx = SessionContext::new_with_config(config);
    let tables = store::register_tables(&ctx, root).await?;
    check_read_only(sql, &tables)?;
    let opts = SQLOptions::new()
        .with_allow_ddl(false)
        .with_allow_dml(false)
        .with_allow_statements(false);
    let work = async {
        let df = ctx.sql_with_options(sql, opts).await.map_err(df_err)?;
        let schema = Arc::new(df.schema().as_arrow().clone());
        let df = df.limit(0, Some(row_limit + 1)).map_err(df_err)?;
        let batches = df.collect().await.map_err(df_err)?;
        Ok::<_, ApiError>((schema, batches))
    };
    let (schema, batches) = tokio::time::timeout(time_limit, work)
        .await
        .map_err(|_| ApiError::SqlTimeout(time_limit))??;
    let rows: usize = batches.iter().map(|b| b.num_rows()).sum();
    if rows > row_limit {
        return Err(ApiError::RowLimit(row_limit));
    }
    Ok(SqlResult {
        schema,
        batches,
        rows,
    })
}

/// `{"columns": [{"name", "type"}], "row_count": n, "rows": [{...}, ...]}`.
pub fn to_json(r: &SqlResult) -> Result<Vec<u8>, ApiError> {
    let columns: Vec<serde_json::Value> = r
        .schema
        .fields()
        .iter()
        .map(|f| serde_json::json!({"name": f.name(), "type": f.data_type().to_string()}))
        .collect();
    let mut rows = Vec::new();
    {
        let mut w = arrow::json::ArrayWriter::new(&mut rows);
        for b in &r.batches {
            w.write(b).map_err(|e| {
                ApiError::NotAcceptable(format!(
                    "a result column cannot be written as JSON ({e}); ask for format \"arrow\""
                ))
            })?;
        }
        w.finish()
            .map_err(|e| ApiError::Internal(format!("JSON writer: {e}")))?;
    }
    if rows.is_empty() {
        rows.extend_from_slice(b"[]");
    }
    let head = serde_json::to_string(&columns)
        .map_err(|e| ApiError::Internal(format!("JSON writer: {e}")))?;
    let mut out = Vec::with_capacity(rows.len() + head.len() + 64);
    out.extend_from_slice(
        format!("{{\"columns\":{head},\"row_count\":{},\"rows\":", r.rows).as_bytes(),
    );
    out.extend_from_slice(&rows);
    out.push(b'}');
    Ok(out)
}

/// Arrow IPC stream bytes.
pub fn to_arrow(r: &SqlResult) -> Result<Vec<u8>, ApiError> {
    let mut out = Vec::new();
    let mut w = arrow::ipc::writer::StreamWriter::try_new(&mut out, &r.schema)
        .map_err(|e| ApiError::Internal(format!("Arrow writer: {e}")))?;
    for b in &r.batches {
        w.write(b)
            .map_err(|e| ApiError::Internal(format!("Arrow writer: {e}")))?;
    }
    w.finish()
        .map_err(|e| ApiError::Internal(format!("Arrow writer: {e}")))?;
    drop(w);
    Ok(out)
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

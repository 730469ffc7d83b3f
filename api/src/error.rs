//! The one error type of the API and the one place where errors become HTTP statuses: every
//! failure answers JSON `{"error": "<what was wrong>", "code": "<machine-readable code>"}`.
//! Anything caused by the request is a 4xx; only a broken store or server is a 5xx.

use axum::extract::rejection::{JsonRejection, QueryRejection};
use axum::http::header::{self, InvalidHeaderValue};
use axum::http::{HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use mcrl_sql::SqlError;
use mcrl_store::StoreError;

use crate::responses::ErrorBody;

#[derive(Debug, thiserror::Error)]
pub enum ApiError {
    /// The request is well-formed JSON but says something invalid (bad k, wrong dims, NaN…).
    #[error("{0}")]
    BadRequest(String),
    /// The body could not be read as the expected JSON (status chosen by the extractor:
    /// 400 syntax, 413 too large, 415 content type, 422 wrong types or fields).
    #[error("{message}")]
    Body { status: StatusCode, message: String },
    #[error("{0}")]
    NotFound(String),
    #[error("method not allowed for this endpoint")]
    MethodNotAllowed,
    #[error("missing or invalid bearer token")]
    Unauthorized,
    /// SQL that is not a single read-only query.
    #[error("{0}")]
    ForbiddenSql(String),
    /// SQL that fails to parse, plan or run because of the query itself.
    #[error("{0}")]
    Sql(String),
    #[error("the result has more than {0} rows; add a LIMIT or aggregate")]
    RowLimit(usize),
    #[error("the query ran longer than {0:?} (--sql-timeout-s) and was cancelled; narrow it with a WHERE on split/log, select fewer columns or add a LIMIT")]
    SqlTimeout(std::time::Duration),
    /// The query was cancelled (its client went away, or it timed out meanwhile).
    #[error("the query was cancelled")]
    Cancelled,
    /// The query needs more working memory than one query may have.
    #[error("the query needs more than {} MiB of working memory (--sql-memory-mb); filter earlier (WHERE on split/log), select fewer columns, aggregate, or add a LIMIT ({detail})", limit >> 20)]
    SqlMemory { limit: usize, detail: String },
    /// A function, aggregate or literal would build a value over the per-value cap.
    #[error("{0}")]
    ValueTooLarge(String),
    /// The encoded result would be larger than the byte cap.
    #[error("the result is larger than {} MiB (--sql-max-bytes) after {rows} rows; select fewer columns (image and state are large), add a WHERE or a LIMIT, or aggregate", cap >> 20)]
    ResultTooLarge { cap: usize, rows: usize },
    /// Too many requests of one kind at once: try again after `retry_after_s`.
    #[error("{message}")]
    Busy { message: String, retry_after_s: u64 },
    #[error("{0}")]
    NotAcceptable(String),
    /// A feature this build lacks (querying by raw windows without `--features torch`).
    #[error("{0}")]
    NotImplemented(String),
    /// The server is busy, timed out, or the store is (temporarily) unreadable.
    #[error("{0}")]
    Unavailable(String),
    /// Startup or store problems that are not the client's doing.
    #[error("store error: {0}")]
    Store(String),
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
    #[error("internal error: {0}")]
    Internal(String),
}

impl ApiError {
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Body { status, .. } => *status,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::ForbiddenSql(_) => StatusCode::FORBIDDEN,
            ApiError::Sql(_) => StatusCode::BAD_REQUEST,
            ApiError::RowLimit(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::SqlTimeout(_) | ApiError::Cancelled => StatusCode::REQUEST_TIMEOUT,
            ApiError::SqlMemory { .. }
            | ApiError::ValueTooLarge(_)
            | ApiError::ResultTooLarge { .. } => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::Busy { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::NotAcceptable(_) => StatusCode::NOT_ACCEPTABLE,
            ApiError::NotImplemented(_) => StatusCode::NOT_IMPLEMENTED,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::Store(_) | ApiError::Io(_) | ApiError::Internal(_) => {
                StatusCode::INTERNAL_SERVER_ERROR
            }
        }
    }

    pub fn code(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad_request",
            ApiError::Body { status, .. } => match status.as_u16() {
                413 => "body_too_large",
                415 => "unsupported_media_type",
                422 => "invalid_body",
                _ => "malformed_json",
            },
            ApiError::NotFound(_) => "not_found",
            ApiError::Unauthorized => "unauthorized",
            ApiError::MethodNotAllowed => "method_not_allowed",
            ApiError::ForbiddenSql(_) => "forbidden_sql",
            ApiError::Sql(_) => "sql_error",
            ApiError::RowLimit(_) => "row_limit_exceeded",
            ApiError::SqlTimeout(_) => "sql_timeout",
            ApiError::Cancelled => "cancelled",
            ApiError::SqlMemory { .. } => "sql_memory_limit",
            ApiError::ValueTooLarge(_) => "value_too_large",
            ApiError::ResultTooLarge { .. } => "result_too_large",
            ApiError::Busy { .. } => "busy",
            ApiError::NotAcceptable(_) => "not_acceptable",
            ApiError::NotImplemented(_) => "not_implemented",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::Store(_) => "store_error",
            ApiError::Io(_) => "io_error",
            ApiError::Internal(_) => "internal",
        }
    }

    pub fn bad(msg: impl Into<String>) -> Self {
        ApiError::BadRequest(msg.into())
    }
}

impl From<JsonRejection> for ApiError {
    fn from(r: JsonRejection) -> Self {
        let status = r.status();
        let message = match status.as_u16() {
            413 => "request body is larger than the server's limit".to_string(),
            _ => r.body_text(),
        };
        ApiError::Body { status, message }
    }
}

/// Query parameters that do not parse are the request's fault.
impl From<QueryRejection> for ApiError {
    fn from(r: QueryRejection) -> Self {
        ApiError::BadRequest(r.body_text())
    }
}

/// A blocking task (store read, search, encoder) that panicked or was cancelled.
impl From<tokio::task::JoinError> for ApiError {
    fn from(e: tokio::task::JoinError) -> Self {
        ApiError::Internal(format!("a background task failed: {e}"))
    }
}

impl From<InvalidHeaderValue> for ApiError {
    fn from(e: InvalidHeaderValue) -> Self {
        ApiError::Internal(format!("a response header could not be written: {e}"))
    }
}

/// Store and SQL-registration errors (a `StoreError` reads the same through `SqlError`, which
/// wraps it transparently) are the store's, not the client's.
impl From<SqlError> for ApiError {
    fn from(e: SqlError) -> Self {
        ApiError::Store(e.to_string())
    }
}

impl From<StoreError> for ApiError {
    fn from(e: StoreError) -> Self {
        ApiError::Store(e.to_string())
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        if status.is_server_error() {
            tracing::warn!(error = %self, "request failed");
        }
        let body = ErrorBody {
            error: self.to_string(),
            code: self.code().to_string(),
        };
        let mut resp = (status, Json(body)).into_response();
        match self {
            ApiError::Unauthorized => {
                resp.headers_mut()
                    .insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
            }
            ApiError::Busy { retry_after_s, .. } => {
                resp.headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from(retry_after_s));
            }
            _ => {}
        }
        resp
    }
}

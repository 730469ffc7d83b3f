//! Per-value caps for the SQL functions that can build values far larger than their inputs.
//!
//! DataFusion's memory pool only sees what operators reserve (hash tables, sort buffers,
//! aggregate states); a scalar function allocates its output directly. `repeat('x', 1.5e9)`,
//! `lpad(s, 1e9)`, `array_repeat(x, 1e9)`, `range(1e12)`, `replace`/`regexp_replace` with a long
//! replacement or `concat` of many large arguments would allocate gigabytes before the pool could
//! say no. Every such function is re-registered in the query's session under its own name as a
//! [`CappedUdf`]: it estimates the output of each call from its arguments *before* calling the
//! real function and refuses a call whose values would exceed the per-value cap or whose whole
//! output would exceed the per-call cap; after the call it checks the real output the same way.
//! `||` is planned onto a capped function too (see [`CapPlanner`]), and `array_agg`/`string_agg`
//! are wrapped so that one aggregated value stays under the cap ([`CappedUdaf`]). Each call also
//! checks the query's cancel flag, so a query that timed out stops at the next function call.

use std::fmt;
use std::hash::{Hash, Hasher};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use arrow::array::{Array, ArrayRef, AsArray, BooleanArray};
use arrow::compute::cast;
use arrow::datatypes::{DataType, FieldRef, Int64Type};
use datafusion::common::config::ConfigOptions;
use datafusion::common::tree_node::{Transformed, TreeNode};
use datafusion::common::{DFSchema, Result, ScalarValue};
use datafusion::error::DataFusionError;
use datafusion::logical_expr::expr::ScalarFunction;
use datafusion::logical_expr::function::{AccumulatorArgs, StateFieldsArgs};
use datafusion::logical_expr::planner::{ExprPlanner, PlannerResult, RawBinaryExpr};
use datafusion::logical_expr::simplify::{ExprSimplifyResult, SimplifyContext};
use datafusion::logical_expr::sort_properties::{ExprProperties, SortProperties};
use datafusion::logical_expr::udf_eq::UdfEq;
use datafusion::logical_expr::{
    Accumulator, AggregateUDF, AggregateUDFImpl, ColumnarValue, Documentation, EmitTo, Expr,
    ExprSchemable, GroupsAccumulator, ReturnFieldArgs, ScalarFunctionArgs, ScalarUDF,
    ScalarUDFImpl, Signature, TypeSignature, Volatility,
};
use datafusion::sql::sqlparser::ast::BinaryOperator;

/// The limits one query's functions run under, shared by all its capped functions.
#[derive(Debug)]
pub struct Caps {
    /// Largest value (one string, binary or list) a function may build.
    pub value_bytes: usize,
    /// Largest total output of one function call (one batch).
    pub call_bytes: usize,
    /// Set when the query was cancelled (timed out, or its client went away).
    pub cancelled: AtomicBool,
    /// When the query's time is up: it stops itself then, even before the caller notices.
    pub deadline: Instant,
}

impl Caps {
    pub fn new(value_bytes: usize, call_bytes: usize, deadline: Instant) -> Arc<Self> {
        Arc::new(Self {
            value_bytes,
            call_bytes,
            cancelled: AtomicBool::new(false),
            deadline,
        })
    }

    pub fn cancel(&self) {
        self.cancelled.store(true, Ordering::SeqCst);
    }

    pub(crate) fn check_cancelled(&self) -> Result<()> {
        if self.cancelled.load(Ordering::Relaxed) || Instant::now() >= self.deadline {
            return Err(DataFusionError::External(Box::new(CapError::Cancelled)));
        }
        Ok(())
    }
}

/// Why a capped function refused to run; found again by [`cap_error`] when the error comes
/// back out of DataFusion, to answer with its own status and code.
#[derive(Debug)]
pub enum CapError {
    /// One value would be larger than the per-value cap.
    Value {
        function: String,
        bytes: u128,
        cap: usize,
    },
    /// One call's output (a batch of values) would be larger than the per-call cap.
    Call {
        function: String,
        bytes: u128,
        cap: usize,
    },
    /// The query was cancelled while it ran.
    Cancelled,
}

impl fmt::Display for CapError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            CapError::Value {
                function,
                bytes,
                cap,
            } => write!(
                f,
                "{function}(…) would build a value of {} where one value may be at most {} \
                 (--sql-max-value-kb); build smaller values or return the rows instead",
                human(*bytes),
                human(*cap as u128)
            ),
            CapError::Call {
                function,
                bytes,
                cap,
            } => write!(
                f,
                "{function}(…) would build {} for one batch of rows where at most {} is \
                 allowed; build smaller values",
                human(*bytes),
                human(*cap as u128)
            ),
            CapError::Cancelled => write!(f, "the query was cancelled"),
        }
    }
}

impl std::error::Error for CapError {}

/// Bytes as a short human number.
pub fn human(b: u128) -> String {
    const K: u128 = 1024;
    if b >= K * K * K {
        format!("{:.1} GiB", b as f64 / (K * K * K) as f64)
    } else if b >= K * K {
        format!("{:.1} MiB", b as f64 / (K * K) as f64)
    } else if b >= K {
        format!("{:.1} KiB", b as f64 / K as f64)
    } else {
        format!("{b} B")
    }
}

/// The [`CapError`] somewhere inside a DataFusion error, if any.
pub fn cap_error(e: &DataFusionError) -> Option<&CapError> {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(err) = cur {
        if let Some(c) = err.downcast_ref::<CapError>() {
            return Some(c);
        }
        if let Some(DataFusionError::External(inner)) = err.downcast_ref::<DataFusionError>() {
            if let Some(c) = inner.downcast_ref::<CapError>() {
                return Some(c);
            }
        }
        if let Some(DataFusionError::Shared(inner)) = err.downcast_ref::<DataFusionError>() {
            if let Some(c) = cap_error(inner) {
                return Some(c);
            }
        }
        if let Some(DataFusionError::Context(_, inner)) = err.downcast_ref::<DataFusionError>() {
            if let Some(c) = cap_error(inner) {
                return Some(c);
            }
        }
        if let Some(arrow::error::ArrowError::ExternalError(inner)) =
            err.downcast_ref::<arrow::error::ArrowError>()
        {
            if let Some(c) = inner.downcast_ref::<CapError>() {
                return Some(c);
            }
            if let Some(d) = inner.downcast_ref::<DataFusionError>() {
                if let Some(c) = cap_error(d) {
                    return Some(c);
                }
            }
        }
        cur = err.source();
    }
    None
}

/// How a function's output size follows from its arguments.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
enum Growth {
    /// `repeat(s, n)`: |s| · n.
    Repeat,
    /// `lpad/rpad(s, n [, fill])`: n characters.
    Pad,
    /// `array_repeat(x, n)`: n copies of x.
    ArrayRepeat,
    /// `array_resize(list, n [, fill])`: n elements.
    ArrayResize,
    /// `range/generate_series([start,] stop [, step])` as a scalar function: a list.
    Range,
    /// `replace(s, from, to)`: every occurrence of `from` becomes `to`.
    Replace,
    /// `regexp_replace(s, pattern, replacement [, flags])`.
    RegexpReplace,
    /// `array_to_string(list, sep [, null])`: the separator once per element.
    ArrayToString,
    /// `array_replace*(list, from, to [, n])`: `to` once per element.
    ArrayReplace,
    /// `concat_ws(sep, …)`: the separator between the arguments.
    ConcatWs,
    /// The sum of the arguments (`concat`, `array_concat`, `make_array`, `||` …).
    Sum,
    /// At most a small multiple of the input (`upper`, `to_hex`, `translate` …): checked after
    /// the call only.
    After,
}

/// The functions that get a cap, and how their output grows.
fn growth(name: &str) -> Option<Growth> {
    Some(match name {
        "repeat" => Growth::Repeat,
        "lpad" | "rpad" => Growth::Pad,
        "array_repeat" | "list_repeat" => Growth::ArrayRepeat,
        "array_resize" | "list_resize" => Growth::ArrayResize,
        "range" | "generate_series" => Growth::Range,
        "replace" => Growth::Replace,
        "regexp_replace" => Growth::RegexpReplace,
        "array_to_string" | "list_to_string" | "array_join" | "list_join" => Growth::ArrayToString,
        "array_replace" | "list_replace" | "array_replace_n" | "list_replace_n"
        | "array_replace_all" | "list_replace_all" => Growth::ArrayReplace,
        "concat_ws" => Growth::ConcatWs,
        "concat" | "array_concat" | "array_cat" | "list_concat" | "list_cat" | "make_array"
        | "make_list" | "array_append" | "list_append" | "array_push_back" | "list_push_back"
        | "array_prepend" | "list_prepend" | "array_push_front" | "list_push_front" | "map"
        | "make_map" | "arrays_zip" | "list_zip" | "array_union" | "list_union"
        | MCRL_CONCAT_OP => Growth::Sum,
        "upper"
        | "lower"
        | "initcap"
        | "translate"
        | "overlay"
        | "to_hex"
        | "encode"
        | "decode"
        | "string_to_array"
        | "string_to_list"
        | "regexp_split_to_array"
        | "reverse"
        | "array_reverse"
        | "list_reverse"
        | "flatten"
        | "array_distinct"
        | "list_distinct"
        | "array_intersect"
        | "list_intersect"
        | "array_except"
        | "list_except"
        | "array_sort"
        | "list_sort"
        | "to_char"
        | "date_format"
        | "substr_index"
        | "substring_index"
        | "split_part"
        | "btrim"
        | "ltrim"
        | "rtrim"
        | "array_slice"
        | "list_slice"
        | "array_remove"
        | "array_remove_n"
        | "array_remove_all"
        | "array_pop_back"
        | "array_pop_front"
        | "map_keys"
        | "map_values"
        | "map_entries"
        | "map_extract"
        | "array_compact" => Growth::After,
        _ => return None,
    })
}

/// Approximate bytes of each row of an array (data and offsets; for lists, their elements).
fn row_bytes(a: &dyn Array) -> Vec<u128> {
    let n = a.len();
    let per = |total: usize, len: usize| -> u128 {
        if len == 0 {
            0
        } else {
            (total as u128).div_ceil(len as u128)
        }
    };
    match a.data_type() {
        DataType::Utf8 => {
            let s = a.as_string::<i32>();
            (0..n).map(|i| s.value_length(i) as u128 + 4).collect()
        }
        DataType::LargeUtf8 => {
            let s = a.as_string::<i64>();
            (0..n).map(|i| s.value_length(i) as u128 + 8).collect()
        }
        DataType::Utf8View => {
            let s = a.as_string_view();
            (0..n).map(|i| s.value(i).len() as u128 + 16).collect()
        }
        DataType::Binary => {
            let s = a.as_binary::<i32>();
            (0..n).map(|i| s.value_length(i) as u128 + 4).collect()
        }
        DataType::LargeBinary => {
            let s = a.as_binary::<i64>();
            (0..n).map(|i| s.value_length(i) as u128 + 8).collect()
        }
        DataType::BinaryView => {
            let s = a.as_binary_view();
            (0..n).map(|i| s.value(i).len() as u128 + 16).collect()
        }
        DataType::List(_) => {
            let l = a.as_list::<i32>();
            let child = l.values();
            let e = per(child.get_array_memory_size(), child.len());
            (0..n).map(|i| l.value_length(i) as u128 * e + 4).collect()
        }
        DataType::LargeList(_) => {
            let l = a.as_list::<i64>();
            let child = l.values();
            let e = per(child.get_array_memory_size(), child.len());
            (0..n).map(|i| l.value_length(i) as u128 * e + 8).collect()
        }
        DataType::FixedSizeList(_, size) => {
            let l = a.as_fixed_size_list();
            let child = l.values();
            let e = per(child.get_array_memory_size(), child.len());
            vec![*size as u128 * e; n]
        }
        dt => match dt.primitive_width() {
            Some(w) => vec![w as u128; n],
            None => vec![per(a.get_array_memory_size(), n); n],
        },
    }
}

/// Bytes of a scalar's value.
pub(crate) fn scalar_bytes(s: &ScalarValue) -> u128 {
    match s {
        ScalarValue::Utf8(v) | ScalarValue::LargeUtf8(v) | ScalarValue::Utf8View(v) => {
            v.as_ref().map_or(0, |s| s.len()) as u128
        }
        ScalarValue::Binary(v)
        | ScalarValue::LargeBinary(v)
        | ScalarValue::BinaryView(v)
        | ScalarValue::FixedSizeBinary(_, v) => v.as_ref().map_or(0, |s| s.len()) as u128,
        ScalarValue::List(a) => a.get_array_memory_size() as u128,
        ScalarValue::LargeList(a) => a.get_array_memory_size() as u128,
        ScalarValue::FixedSizeList(a) => a.get_array_memory_size() as u128,
        ScalarValue::Struct(a) => a.get_array_memory_size() as u128,
        ScalarValue::Map(a) => a.get_array_memory_size() as u128,
        other => other.size() as u128,
    }
}

/// Per-row bytes of an argument (a scalar counts for every row).
fn arg_bytes(v: &ColumnarValue, rows: usize) -> Vec<u128> {
    match v {
        ColumnarValue::Array(a) => row_bytes(a.as_ref()),
        ColumnarValue::Scalar(s) => vec![scalar_bytes(s); rows.max(1)],
    }
}

/// Per-row element counts of a list argument.
fn list_lens(v: &ColumnarValue, rows: usize) -> Vec<u128> {
    let of = |a: &dyn Array| -> Vec<u128> {
        match a.data_type() {
            DataType::List(_) => {
                let l = a.as_list::<i32>();
                (0..l.len()).map(|i| l.value_length(i) as u128).collect()
            }
            DataType::LargeList(_) => {
                let l = a.as_list::<i64>();
                (0..l.len()).map(|i| l.value_length(i) as u128).collect()
            }
            DataType::FixedSizeList(_, n) => vec![*n as u128; a.len()],
            _ => vec![0; a.len()],
        }
    };
    match v {
        ColumnarValue::Array(a) => of(a.as_ref()),
        ColumnarValue::Scalar(s) => match s.to_array_of_size(1) {
            Ok(a) => vec![of(a.as_ref()).first().copied().unwrap_or(0); rows.max(1)],
            Err(_) => vec![0; rows.max(1)],
        },
    }
}

/// Per-row integers of an argument (nulls and non-integers: `None`).
fn ints(v: &ColumnarValue, rows: usize) -> Vec<Option<i64>> {
    let arr = match v {
        ColumnarValue::Array(a) => a.clone(),
        ColumnarValue::Scalar(s) => match s.to_array_of_size(1) {
            Ok(a) => a,
            Err(_) => return vec![None; rows.max(1)],
        },
    };
    let as_int = match arr.data_type() {
        DataType::Int64 => Ok(arr.clone()),
        dt if dt.is_numeric() => cast(&arr, &DataType::Int64),
        DataType::Date32 | DataType::Date64 | DataType::Timestamp(_, _) => cast(
            &arr,
            &DataType::Timestamp(arrow::datatypes::TimeUnit::Millisecond, None),
        )
        .and_then(|t| cast(&t, &DataType::Int64)),
        _ => return vec![None; rows.max(1)],
    };
    let Ok(a) = as_int else {
        return vec![None; rows.max(1)];
    };
    let a = a.as_primitive::<Int64Type>();
    let vals: Vec<Option<i64>> = a.iter().collect();
    match v {
        ColumnarValue::Scalar(_) => vec![vals.first().copied().flatten(); rows.max(1)],
        ColumnarValue::Array(_) => vals,
    }
}

/// Per-row step of a `range` call in the units of [`ints`] (milliseconds for dates, times and
/// intervals; a month counts as 28 days, so that the element count is over-estimated).
fn steps(v: &ColumnarValue, rows: usize) -> Vec<Option<f64>> {
    use arrow::datatypes::IntervalMonthDayNanoType;
    const DAY_MS: f64 = 86_400_000.0;
    let mdn = |months: i32, days: i32, nanos: i64| -> f64 {
        (months as f64 * 28.0 + days as f64) * DAY_MS + nanos as f64 / 1e6
    };
    let interval = |s: &ScalarValue| -> Option<f64> {
        match s {
            ScalarValue::IntervalMonthDayNano(Some(i)) => {
                Some(mdn(i.months, i.days, i.nanoseconds))
            }
            ScalarValue::IntervalDayTime(Some(i)) => {
                Some(i.days as f64 * DAY_MS + i.milliseconds as f64)
            }
            ScalarValue::IntervalYearMonth(Some(m)) => Some(mdn(*m, 0, 0)),
            _ => None,
        }
    };
    match v {
        ColumnarValue::Scalar(s) if interval(s).is_some() => vec![interval(s); rows.max(1)],
        ColumnarValue::Array(a)
            if matches!(
                a.data_type(),
                DataType::Interval(arrow::datatypes::IntervalUnit::MonthDayNano)
            ) =>
        {
            a.as_primitive::<IntervalMonthDayNanoType>()
                .iter()
                .map(|i| i.map(|i| mdn(i.months, i.days, i.nanoseconds)))
                .collect()
        }
        _ => ints(v, rows)
            .into_iter()
            .map(|n| n.map(|n| n as f64))
            .collect(),
    }
}

/// Whether a scalar string argument contains `c` (arrays: assume it does).
fn flag(v: Option<&ColumnarValue>, c: char) -> bool {
    match v {
        None => false,
        Some(ColumnarValue::Scalar(
            ScalarValue::Utf8(Some(f))
            | ScalarValue::LargeUtf8(Some(f))
            | ScalarValue::Utf8View(Some(f)),
        )) => f.contains(c),
        Some(ColumnarValue::Scalar(_)) => false,
        Some(ColumnarValue::Array(_)) => true,
    }
}

/// Whether a scalar string argument is pure ASCII (arrays: assume not).
fn ascii(v: Option<&ColumnarValue>) -> bool {
    match v {
        None => true,
        Some(ColumnarValue::Scalar(
            ScalarValue::Utf8(Some(f))
            | ScalarValue::LargeUtf8(Some(f))
            | ScalarValue::Utf8View(Some(f)),
        )) => f.is_ascii(),
        Some(ColumnarValue::Scalar(_)) => true,
        Some(ColumnarValue::Array(_)) => false,
    }
}

/// Bytes of each row of `range` / `generate_series(start?, stop, step?)`: 8 per element.
fn range_sizes(args: &[ColumnarValue], rows: usize) -> Option<Vec<u128>> {
    let (start, stop, step) = match args.len() {
        0 => return None,
        1 => (
            vec![Some(0); rows],
            ints(&args[0], rows),
            vec![Some(1.0); rows],
        ),
        2 => (
            ints(&args[0], rows),
            ints(&args[1], rows),
            vec![Some(1.0); rows],
        ),
        _ => (
            ints(&args[0], rows),
            ints(&args[1], rows),
            steps(&args[2], rows),
        ),
    };
    let sizes = start
        .into_iter()
        .zip(stop)
        .zip(step)
        .map(|((a, b), s)| match (a, b, s) {
            (Some(a), Some(b), Some(s)) if s != 0.0 => {
                let span = (b as f64 - a as f64).abs();
                // `as` saturates: an absurd count stays absurd, never wraps.
                ((span / s.abs()) as u128 + 1).saturating_mul(8)
            }
            _ => 8,
        })
        .collect();
    Some(sizes)
}

/// How many `$n` references a `regexp_replace` replacement has (8 when it is a column).
fn replacement_refs(arg: Option<&ColumnarValue>) -> u128 {
    match arg {
        Some(ColumnarValue::Scalar(ScalarValue::Utf8(Some(r))))
        | Some(ColumnarValue::Scalar(ScalarValue::LargeUtf8(Some(r))))
        | Some(ColumnarValue::Scalar(ScalarValue::Utf8View(Some(r)))) => {
            r.matches('$').count() as u128
        }
        Some(ColumnarValue::Array(_)) => 8,
        _ => 0,
    }
}

/// Estimated bytes of each output row, before the call (`None`: no estimate, check after).
fn estimate(g: Growth, args: &[ColumnarValue], rows: usize) -> Option<Vec<u128>> {
    let rows = rows.max(1);
    let at = |i: usize| args.get(i);
    let bytes = |i: usize| at(i).map_or(vec![0; rows], |a| arg_bytes(a, rows));
    let count = |i: usize| -> Vec<u128> {
        at(i).map_or(vec![0; rows], |a| {
            ints(a, rows)
                .into_iter()
                .map(|n| n.unwrap_or(0).max(0) as u128)
                .collect()
        })
    };
    let zip = |a: Vec<u128>, b: Vec<u128>, f: &dyn Fn(u128, u128) -> u128| -> Vec<u128> {
        a.into_iter().zip(b).map(|(x, y)| f(x, y)).collect()
    };
    Some(match g {
        Growth::Repeat => zip(bytes(0), count(1), &|s, n| s.saturating_mul(n)),
        Growth::Pad => {
            let w = if ascii(at(2)) { 1 } else { 4 };
            zip(bytes(0), count(1), &|s, n| s.max(n.saturating_mul(w)))
        }
        Growth::ArrayRepeat => zip(bytes(0), count(1), &|e, n| (e + 8).saturating_mul(n)),
        Growth::ArrayResize => {
            let lens = at(0).map_or(vec![0; rows], |a| list_lens(a, rows));
            let per: Vec<u128> = zip(bytes(0), lens, &|b, l| {
                b.checked_div(l).map_or(16, |p| p + 8)
            });
            let per = zip(per, bytes(2), &|p, f| p.max(f + 8));
            zip(per, count(1), &|p, n| p.saturating_mul(n))
        }
        Growth::Range => range_sizes(args, rows)?,
        Growth::Replace => {
            let (s, from, to) = (bytes(0), bytes(1), bytes(2));
            s.into_iter()
                .zip(from)
                .zip(to)
                .map(|((s, f), t)| {
                    // Offsets are counted in the row sizes; take them out of `from`.
                    let f = f.saturating_sub(4);
                    let hits = s.checked_div(f).unwrap_or(s + 1);
                    s + hits.saturating_mul(t)
                })
                .collect()
        }
        Growth::RegexpReplace => {
            let global = flag(at(3), 'g');
            let refs = replacement_refs(at(2));
            zip(bytes(0), bytes(2), &|s, r| {
                let copies = refs.saturating_mul(s);
                if global {
                    (s + 1).saturating_mul(r + 1).saturating_add(copies)
                } else {
                    s + r + copies
                }
            })
        }
        Growth::ArrayToString => {
            let lens = at(0).map_or(vec![0; rows], |a| list_lens(a, rows));
            let sep = zip(bytes(1), bytes(2), &|s, n| s.max(n));
            let per_elem = zip(lens, sep, &|l, s| l.saturating_mul(s + 24));
            zip(bytes(0), per_elem, &|b, e| b.saturating_mul(2) + e)
        }
        Growth::ArrayReplace => {
            let lens = at(0).map_or(vec![0; rows], |a| list_lens(a, rows));
            let repl = zip(lens, bytes(2), &|l, t| l.saturating_mul(t));
            zip(bytes(0), repl, &|b, r| b + r)
        }
        Growth::ConcatWs => {
            let sep = bytes(0);
            let mut total = vec![0u128; rows];
            for i in 1..args.len() {
                for (t, (b, s)) in total.iter_mut().zip(bytes(i).into_iter().zip(&sep)) {
                    *t = t.saturating_add(b + s);
                }
            }
            total
        }
        Growth::Sum => {
            let mut total = vec![0u128; rows];
            for i in 0..args.len() {
                for (t, b) in total.iter_mut().zip(bytes(i)) {
                    *t = t.saturating_add(b);
                }
            }
            total
        }
        Growth::After => return None,
    })
}

/// Checks estimated or real row sizes against the caps.
fn check(name: &str, caps: &Caps, sizes: &[u128], rows: usize) -> Result<()> {
    let max = sizes.iter().copied().max().unwrap_or(0);
    if max > caps.value_bytes as u128 {
        return Err(DataFusionError::External(Box::new(CapError::Value {
            function: name.to_string(),
            bytes: max,
            cap: caps.value_bytes,
        })));
    }
    // A scalar result stands for every row of the batch it is used in.
    let total: u128 = if sizes.len() == 1 {
        max.saturating_mul(rows.max(1) as u128)
    } else {
        sizes.iter().sum()
    };
    if total > caps.call_bytes as u128 {
        return Err(DataFusionError::External(Box::new(CapError::Call {
            function: name.to_string(),
            bytes: total,
            cap: caps.call_bytes,
        })));
    }
    Ok(())
}

/// Pointer identity for the shared caps (two sessions' functions are different functions).
#[derive(Clone, Debug)]
struct CapsRef(Arc<Caps>);

impl PartialEq for CapsRef {
    fn eq(&self, other: &Self) -> bool {
        Arc::ptr_eq(&self.0, &other.0)
    }
}
impl Eq for CapsRef {}
impl Hash for CapsRef {
    fn hash<H: Hasher>(&self, state: &mut H) {
        (Arc::as_ptr(&self.0) as usize).hash(state);
    }
}

/// A scalar function under the caps; everything but `invoke_with_args` (and `simplify`, which
/// may fold literals) is the wrapped function's.
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct CappedUdf {
    inner: UdfEq<Arc<dyn ScalarUDFImpl>>,
    growth: Growth,
    caps: CapsRef,
}

impl CappedUdf {
    fn wrap(udf: &ScalarUDF, caps: &Arc<Caps>) -> Option<ScalarUDF> {
        let growth = std::iter::once(udf.name())
            .chain(udf.aliases().iter().map(String::as_str))
            .find_map(growth)?;
        Some(ScalarUDF::new_from_impl(Self {
            inner: udf.inner().clone().into(),
            growth,
            caps: CapsRef(caps.clone()),
        }))
    }
}

/// Replaces calls of the (uncapped) built-in functions that `simplify` may have produced by
/// their capped versions.
fn rewrap(expr: Expr, caps: &Arc<Caps>) -> Result<Expr> {
    expr.transform_up(|e| match e {
        Expr::ScalarFunction(ScalarFunction { func, args }) if !func.inner().is::<CappedUdf>() => {
            match CappedUdf::wrap(&func, caps) {
                Some(w) => Ok(Transformed::yes(Expr::ScalarFunction(ScalarFunction {
                    func: Arc::new(w),
                    args,
                }))),
                None => Ok(Transformed::no(Expr::ScalarFunction(ScalarFunction {
                    func,
                    args,
                }))),
            }
        }
        other => Ok(Transformed::no(other)),
    })
    .map(|t| t.data)
}

impl ScalarUDFImpl for CappedUdf {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn aliases(&self) -> &[String] {
        self.inner.aliases()
    }
    fn schema_name(&self, args: &[Expr]) -> Result<String> {
        self.inner.schema_name(args)
    }
    fn signature(&self) -> &Signature {
        self.inner.signature()
    }
    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        self.inner.return_type(arg_types)
    }
    fn with_updated_config(&self, config: &ConfigOptions) -> Option<ScalarUDF> {
        let updated = self.inner.with_updated_config(config)?;
        Some(ScalarUDF::new_from_impl(Self {
            inner: updated.inner().clone().into(),
            growth: self.growth,
            caps: self.caps.clone(),
        }))
    }
    fn return_field_from_args(&self, args: ReturnFieldArgs) -> Result<FieldRef> {
        self.inner.return_field_from_args(args)
    }
    fn is_strict(&self) -> bool {
        self.inner.is_strict()
    }
    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let caps = &self.caps.0;
        caps.check_cancelled()?;
        let rows = args.number_rows;
        if let Some(sizes) = estimate(self.growth, &args.args, rows) {
            check(self.name(), caps, &sizes, rows)?;
        }
        let out = self.inner.invoke_with_args(args)?;
        let sizes = match &out {
            ColumnarValue::Array(a) => row_bytes(a.as_ref()),
            ColumnarValue::Scalar(s) => vec![scalar_bytes(s)],
        };
        check(self.name(), caps, &sizes, rows)?;
        Ok(out)
    }
    fn simplify(&self, args: Vec<Expr>, info: &SimplifyContext) -> Result<ExprSimplifyResult> {
        // `concat` folds literal arguments itself: bound the literal it would build.
        let literal: u128 = args
            .iter()
            .map(|a| match a {
                Expr::Literal(s, _) => scalar_bytes(s),
                _ => 0,
            })
            .sum();
        if literal > self.caps.0.value_bytes as u128 {
            return Err(DataFusionError::External(Box::new(CapError::Value {
                function: self.name().to_string(),
                bytes: literal,
                cap: self.caps.0.value_bytes,
            })));
        }
        match self.inner.simplify(args, info)? {
            ExprSimplifyResult::Simplified(e) => {
                Ok(ExprSimplifyResult::Simplified(rewrap(e, &self.caps.0)?))
            }
            original => Ok(original),
        }
    }
    fn short_circuits(&self) -> bool {
        self.inner.short_circuits()
    }
    fn conditional_arguments<'a>(
        &self,
        args: &'a [Expr],
    ) -> Option<(Vec<&'a Expr>, Vec<&'a Expr>)> {
        self.inner.conditional_arguments(args)
    }
    fn output_ordering(&self, inputs: &[ExprProperties]) -> Result<SortProperties> {
        self.inner.output_ordering(inputs)
    }
    fn preserves_lex_ordering(&self, inputs: &[ExprProperties]) -> Result<bool> {
        self.inner.preserves_lex_ordering(inputs)
    }
    fn coerce_types(&self, arg_types: &[DataType]) -> Result<Vec<DataType>> {
        self.inner.coerce_types(arg_types)
    }
    fn documentation(&self) -> Option<&Documentation> {
        self.inner.documentation()
    }
}

/// The name of the function that `a || b` on strings is planned onto.
const MCRL_CONCAT_OP: &str = "mcrl_concat_op";

/// `a || b` on strings: NULL if either side is NULL (unlike `concat`), else the two joined.
#[derive(Debug, PartialEq, Eq, Hash)]
struct ConcatOp {
    signature: Signature,
}

impl ConcatOp {
    fn new() -> Self {
        Self {
            signature: Signature::new(TypeSignature::Any(2), Volatility::Immutable),
        }
    }
}

impl ScalarUDFImpl for ConcatOp {
    fn name(&self) -> &str {
        MCRL_CONCAT_OP
    }
    fn schema_name(&self, args: &[Expr]) -> Result<String> {
        let names: Vec<String> = args.iter().map(|a| a.schema_name().to_string()).collect();
        Ok(names.join(" || "))
    }
    fn signature(&self) -> &Signature {
        &self.signature
    }
    fn return_type(&self, _arg_types: &[DataType]) -> Result<DataType> {
        Ok(DataType::Utf8)
    }
    fn invoke_with_args(&self, args: ScalarFunctionArgs) -> Result<ColumnarValue> {
        let rows = args.number_rows;
        let all_scalar = args
            .args
            .iter()
            .all(|a| matches!(a, ColumnarValue::Scalar(_)));
        let arrays = ColumnarValue::values_to_arrays(&args.args)?;
        let mut out: Option<ArrayRef> = None;
        for a in arrays {
            let a = cast(&a, &DataType::Utf8)?;
            out = Some(match out {
                None => a,
                Some(prev) => Arc::new(
                    arrow::compute::kernels::concat_elements::concat_elements_utf8(
                        prev.as_string::<i32>(),
                        a.as_string::<i32>(),
                    )?,
                ),
            });
        }
        let out = out.unwrap_or_else(|| Arc::new(arrow::array::StringArray::new_null(rows)));
        if all_scalar {
            return Ok(ColumnarValue::Scalar(ScalarValue::try_from_array(&out, 0)?));
        }
        Ok(ColumnarValue::Array(out))
    }
}

/// Plans `||` onto capped functions: strings onto [`ConcatOp`], lists onto the capped
/// `array_concat`/`array_append`/`array_prepend` (DataFusion's own planner would call the
/// uncapped built-ins directly). Registered ahead of DataFusion's planners.
#[derive(Debug)]
pub struct CapPlanner {
    concat_op: Arc<ScalarUDF>,
    array_concat: Option<Arc<ScalarUDF>>,
    array_append: Option<Arc<ScalarUDF>>,
    array_prepend: Option<Arc<ScalarUDF>>,
}

fn list_ndims(t: &DataType) -> usize {
    match t {
        DataType::List(f) | DataType::LargeList(f) | DataType::FixedSizeList(f, _) => {
            1 + list_ndims(f.data_type())
        }
        _ => 0,
    }
}

impl ExprPlanner for CapPlanner {
    fn plan_binary_op(
        &self,
        expr: RawBinaryExpr,
        schema: &DFSchema,
    ) -> Result<PlannerResult<RawBinaryExpr>> {
        if expr.op != BinaryOperator::StringConcat {
            return Ok(PlannerResult::Original(expr));
        }
        let (l, r) = (
            list_ndims(&expr.left.get_type(schema)?),
            list_ndims(&expr.right.get_type(schema)?),
        );
        let func = match (l, r) {
            (0, 0) => {
                let (lt, rt) = (expr.left.get_type(schema)?, expr.right.get_type(schema)?);
                // Binary || binary stays DataFusion's (it cannot be a UTF-8 concat).
                let binary = |t: &DataType| {
                    matches!(
                        t,
                        DataType::Binary | DataType::LargeBinary | DataType::BinaryView
                    )
                };
                if binary(&lt) || binary(&rt) {
                    return Ok(PlannerResult::Original(expr));
                }
                Some(self.concat_op.clone())
            }
            (l, r) if l == r => self.array_concat.clone(),
            (l, r) if l > r => self.array_append.clone(),
            _ => self.array_prepend.clone(),
        };
        match func {
            Some(func) => Ok(PlannerResult::Planned(Expr::ScalarFunction(
                ScalarFunction::new_udf(func, vec![expr.left, expr.right]),
            ))),
            None => Ok(PlannerResult::Original(expr)),
        }
    }
}

/// Replaces the growing scalar functions and aggregates of a session builder by capped
/// versions, and returns the `||` planner to put first.
pub fn install(
    functions: &mut Vec<Arc<ScalarUDF>>,
    aggregates: &mut [Arc<AggregateUDF>],
    caps: &Arc<Caps>,
) -> Arc<CapPlanner> {
    for f in functions.iter_mut() {
        if let Some(w) = CappedUdf::wrap(f, caps) {
            *f = Arc::new(w);
        }
    }
    let concat_op = Arc::new(
        CappedUdf::wrap(&ScalarUDF::new_from_impl(ConcatOp::new()), caps)
            .unwrap_or_else(|| ScalarUDF::new_from_impl(ConcatOp::new())),
    );
    functions.push(concat_op.clone());
    let find = |name: &str| functions.iter().find(|f| f.name() == name).cloned();
    let planner = Arc::new(CapPlanner {
        concat_op,
        array_concat: find("array_concat"),
        array_append: find("array_append"),
        array_prepend: find("array_prepend"),
    });
    for a in aggregates.iter_mut() {
        if matches!(a.name(), "array_agg" | "string_agg") {
            *a = Arc::new(AggregateUDF::new_from_impl(CappedUdaf {
                inner: a.inner().clone().into(),
                caps: CapsRef(caps.clone()),
            }));
        }
    }
    planner
}

/// `array_agg` / `string_agg` whose one aggregated value stays under the per-value cap.
#[derive(Debug, PartialEq, Eq, Hash)]
pub struct CappedUdaf {
    inner: UdfEq<Arc<dyn AggregateUDFImpl>>,
    caps: CapsRef,
}

impl CappedUdaf {
    fn rewrap(&self, udf: Arc<dyn AggregateUDFImpl>) -> Arc<dyn AggregateUDFImpl> {
        Arc::new(Self {
            inner: udf.into(),
            caps: self.caps.clone(),
        })
    }
}

impl AggregateUDFImpl for CappedUdaf {
    fn name(&self) -> &str {
        self.inner.name()
    }
    fn aliases(&self) -> &[String] {
        self.inner.aliases()
    }
    fn schema_name(
        &self,
        params: &datafusion::logical_expr::expr::AggregateFunctionParams,
    ) -> Result<String> {
        self.inner.schema_name(params)
    }
    fn human_display(
        &self,
        params: &datafusion::logical_expr::expr::AggregateFunctionParams,
    ) -> Result<String> {
        self.inner.human_display(params)
    }
    fn window_function_schema_name(
        &self,
        params: &datafusion::logical_expr::expr::WindowFunctionParams,
    ) -> Result<String> {
        self.inner.window_function_schema_name(params)
    }
    fn display_name(
        &self,
        params: &datafusion::logical_expr::expr::AggregateFunctionParams,
    ) -> Result<String> {
        self.inner.display_name(params)
    }
    fn window_function_display_name(
        &self,
        params: &datafusion::logical_expr::expr::WindowFunctionParams,
    ) -> Result<String> {
        self.inner.window_function_display_name(params)
    }
    fn signature(&self) -> &Signature {
        self.inner.signature()
    }
    fn return_type(&self, arg_types: &[DataType]) -> Result<DataType> {
        self.inner.return_type(arg_types)
    }
    fn return_field(&self, arg_fields: &[FieldRef]) -> Result<FieldRef> {
        self.inner.return_field(arg_fields)
    }
    fn is_nullable(&self) -> bool {
        self.inner.is_nullable()
    }
    fn accumulator(&self, acc_args: AccumulatorArgs) -> Result<Box<dyn Accumulator>> {
        Ok(Box::new(CappedAccumulator {
            inner: self.inner.accumulator(acc_args)?,
            name: self.name().to_string(),
            caps: self.caps.0.clone(),
        }))
    }
    fn state_fields(&self, args: StateFieldsArgs) -> Result<Vec<FieldRef>> {
        self.inner.state_fields(args)
    }
    fn groups_accumulator_supported(&self, args: AccumulatorArgs) -> bool {
        self.inner.groups_accumulator_supported(args)
    }
    fn create_groups_accumulator(
        &self,
        args: AccumulatorArgs,
    ) -> Result<Box<dyn GroupsAccumulator>> {
        Ok(Box::new(CappedGroups {
            inner: self.inner.create_groups_accumulator(args)?,
            name: self.name().to_string(),
            caps: self.caps.0.clone(),
        }))
    }
    fn create_sliding_accumulator(&self, args: AccumulatorArgs) -> Result<Box<dyn Accumulator>> {
        Ok(Box::new(CappedAccumulator {
            inner: self.inner.create_sliding_accumulator(args)?,
            name: self.name().to_string(),
            caps: self.caps.0.clone(),
        }))
    }
    fn with_beneficial_ordering(
        self: Arc<Self>,
        beneficial_ordering: bool,
    ) -> Result<Option<Arc<dyn AggregateUDFImpl>>> {
        let inner: Arc<dyn AggregateUDFImpl> = Arc::clone(&self.inner);
        Ok(inner
            .with_beneficial_ordering(beneficial_ordering)?
            .map(|u| self.rewrap(u)))
    }
    fn order_sensitivity(&self) -> datafusion::logical_expr::utils::AggregateOrderSensitivity {
        self.inner.order_sensitivity()
    }
    fn reverse_expr(&self) -> datafusion::logical_expr::ReversedUDAF {
        use datafusion::logical_expr::ReversedUDAF;
        match self.inner.reverse_expr() {
            ReversedUDAF::Reversed(u) => ReversedUDAF::Reversed(Arc::new(
                AggregateUDF::new_from_shared_impl(self.rewrap(u.inner().clone())),
            )),
            other => other,
        }
    }
    fn coerce_types(&self, arg_types: &[DataType]) -> Result<Vec<DataType>> {
        self.inner.coerce_types(arg_types)
    }
    fn default_value(&self, data_type: &DataType) -> Result<ScalarValue> {
        self.inner.default_value(data_type)
    }
    fn supports_null_handling_clause(&self) -> bool {
        self.inner.supports_null_handling_clause()
    }
    fn supports_within_group_clause(&self) -> bool {
        self.inner.supports_within_group_clause()
    }
    fn documentation(&self) -> Option<&Documentation> {
        self.inner.documentation()
    }
}

/// Slack over the value cap for an accumulator's own bookkeeping.
const ACC_OVERHEAD: usize = 64 * 1024;

#[derive(Debug)]
struct CappedAccumulator {
    inner: Box<dyn Accumulator>,
    name: String,
    caps: Arc<Caps>,
}

impl CappedAccumulator {
    fn check_size(&self) -> Result<()> {
        self.caps.check_cancelled()?;
        let size = self.inner.size();
        if size > self.caps.value_bytes + ACC_OVERHEAD {
            return Err(DataFusionError::External(Box::new(CapError::Value {
                function: self.name.clone(),
                bytes: size as u128,
                cap: self.caps.value_bytes,
            })));
        }
        Ok(())
    }
}

impl Accumulator for CappedAccumulator {
    fn update_batch(&mut self, values: &[ArrayRef]) -> Result<()> {
        self.inner.update_batch(values)?;
        self.check_size()
    }
    fn evaluate(&mut self) -> Result<ScalarValue> {
        let v = self.inner.evaluate()?;
        check(&self.name, &self.caps, &[scalar_bytes(&v)], 1)?;
        Ok(v)
    }
    fn size(&self) -> usize {
        self.inner.size()
    }
    fn state(&mut self) -> Result<Vec<ScalarValue>> {
        self.inner.state()
    }
    fn merge_batch(&mut self, states: &[ArrayRef]) -> Result<()> {
        self.inner.merge_batch(states)?;
        self.check_size()
    }
    fn retract_batch(&mut self, values: &[ArrayRef]) -> Result<()> {
        self.inner.retract_batch(values)
    }
    fn supports_retract_batch(&self) -> bool {
        self.inner.supports_retract_batch()
    }
}

struct CappedGroups {
    inner: Box<dyn GroupsAccumulator>,
    name: String,
    caps: Arc<Caps>,
}

impl CappedGroups {
    /// When the groups hold more than the cap on average, one of them is over it: refuse
    /// early rather than after aggregating everything.
    fn check_size(&self, groups: usize) -> Result<()> {
        self.caps.check_cancelled()?;
        let size = self.inner.size();
        let per_group = (self.caps.value_bytes + 1024) as u128;
        if size as u128 > per_group * groups.max(1) as u128 + ACC_OVERHEAD as u128 {
            return Err(DataFusionError::External(Box::new(CapError::Value {
                function: self.name.clone(),
                bytes: size as u128 / groups.max(1) as u128,
                cap: self.caps.value_bytes,
            })));
        }
        Ok(())
    }

    fn check_rows(&self, a: &ArrayRef) -> Result<()> {
        let sizes = row_bytes(a.as_ref());
        let max = sizes.iter().copied().max().unwrap_or(0);
        if max > self.caps.value_bytes as u128 {
            return Err(DataFusionError::External(Box::new(CapError::Value {
                function: self.name.clone(),
                bytes: max,
                cap: self.caps.value_bytes,
            })));
        }
        Ok(())
    }
}

impl GroupsAccumulator for CappedGroups {
    fn update_batch(
        &mut self,
        values: &[ArrayRef],
        group_indices: &[usize],
        opt_filter: Option<&BooleanArray>,
        total_num_groups: usize,
    ) -> Result<()> {
        self.caps.check_cancelled()?;
        self.inner
            .update_batch(values, group_indices, opt_filter, total_num_groups)?;
        self.check_size(total_num_groups)
    }
    fn evaluate(&mut self, emit_to: EmitTo) -> Result<ArrayRef> {
        let a = self.inner.evaluate(emit_to)?;
        self.check_rows(&a)?;
        Ok(a)
    }
    fn state(&mut self, emit_to: EmitTo) -> Result<Vec<ArrayRef>> {
        let s = self.inner.state(emit_to)?;
        for a in &s {
            self.check_rows(a)?;
        }
        Ok(s)
    }
    fn merge_batch(
        &mut self,
        values: &[ArrayRef],
        group_indices: &[usize],
        total_num_groups: usize,
    ) -> Result<()> {
        self.caps.check_cancelled()?;
        self.inner
            .merge_batch(values, group_indices, total_num_groups)?;
        self.check_size(total_num_groups)
    }
    fn convert_to_state(
        &self,
        values: &[ArrayRef],
        opt_filter: Option<&BooleanArray>,
    ) -> Result<Vec<ArrayRef>> {
        self.inner.convert_to_state(values, opt_filter)
    }
    fn size(&self) -> usize {
        self.inner.size()
    }
}

//! Fast extraction of chosen numeric fields: the paths are compiled once into a plan, and the plan
//! into a flat program of steps in wire order, which walks a message a single time, skips every
//! field it does not need (fixed-size runs in one jump, skipped nested structs field by field)
//! and stops after the last requested field. This is the hot path for 400 Hz IMU streams.
//!
//! Also: the header stamp of a message and a view of image messages.

use std::collections::BTreeMap;
use std::sync::Arc;

use super::msgdef::{ArrayKind, FieldDef, FieldKind, MessageLayout, MessageType, Primitive};
use super::value::{
    element_count, message_type_ref, out_of_bounds, skip_elements, skip_field, split_indices,
};
use super::wire::{Cursor, OutOfBounds};
use super::{decode, DecodeError, Value};
use crate::source::MessageEncoding;

/// Which part of a primitive to write into an output slot.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Part {
    /// The number itself (times as seconds).
    Whole,
    /// `sec` of a time.
    Seconds,
    /// `nsec` / `nanosec` of a time.
    Nanoseconds,
}

#[derive(Debug, Clone, Default)]
struct Leaf {
    targets: Vec<(Part, usize)>,
}

#[derive(Debug, Clone)]
enum ElementAction {
    Leaf(Leaf),
    Nested(StructPlan),
}

#[derive(Debug, Clone)]
enum FieldAction {
    /// A single (non-array) value.
    Single(ElementAction),
    /// Chosen elements of an array, by index.
    Elements(BTreeMap<usize, ElementAction>),
}

/// Which fields of one struct to read; fields after the last entry are not walked at all.
#[derive(Debug, Clone)]
pub(crate) struct StructPlan {
    type_index: usize,
    fields: BTreeMap<usize, FieldAction>,
}

impl StructPlan {
    fn new(type_index: usize) -> Self {
        StructPlan {
            type_index,
            fields: BTreeMap::new(),
        }
    }
}

/// Where a step's field is: its type and its index in that type, for skipping it the general way
/// and for naming it in errors.
#[derive(Debug, Clone, Copy)]
struct FieldAt {
    type_index: usize,
    field_index: usize,
}

impl FieldAt {
    fn resolve<'l>(
        &self,
        layout: &'l MessageLayout,
    ) -> Result<(&'l MessageType, &'l FieldDef), DecodeError> {
        let message_type = message_type_ref(layout, self.type_index)?;
        let field = message_type.fields.get(self.field_index).ok_or_else(|| {
            DecodeError::InvalidDefinition {
                type_name: layout.type_name().to_string(),
                line: 0,
                reason: format!("internal field index {} is out of range", self.field_index),
            }
        })?;
        Ok((message_type, field))
    }
}

/// One step of a [`Program`].
#[derive(Debug, Clone)]
enum Step {
    /// `count` fixed-size primitives, skipped in one jump.
    SkipFixed {
        at: FieldAt,
        primitive: Primitive,
        size: usize,
        count: usize,
    },
    /// A field skipped the general way (strings, dynamic arrays, arrays of structs).
    Skip(FieldAt),
    /// One primitive read into its output slots.
    Read {
        at: FieldAt,
        primitive: Primitive,
        targets: Vec<(Part, usize)>,
    },
    /// Chosen elements of an array field, walked by the plan interpreter (`covariance[35]`).
    Elements {
        at: FieldAt,
        elements: BTreeMap<usize, ElementAction>,
    },
}

/// A [`StructPlan`] flattened into steps in wire order, so that reading a message is one loop
/// with no recursion and no map lookups. Reads exactly what the plan's interpreter reads (the
/// rest of each nested struct that the plan enters is skipped, to stay in step), so results
/// and errors are the same; a test holds the two together.
#[derive(Debug, Clone)]
pub(crate) struct Program {
    steps: Vec<Step>,
}

impl Program {
    fn compile(layout: &MessageLayout, plan: &StructPlan) -> Result<Program, DecodeError> {
        let mut steps = Vec::new();
        flatten(layout, plan, &mut steps)?;
        Ok(Program { steps })
    }

    fn run(
        &self,
        layout: &MessageLayout,
        cursor: &mut Cursor<'_>,
        out: &mut [f64],
    ) -> Result<(), DecodeError> {
        let len = cursor.len();
        let oob = |at: &FieldAt, error| match at.resolve(layout) {
            Ok((message_type, field)) => out_of_bounds(error, message_type, field, len),
            Err(internal) => internal,
        };
        for step in &self.steps {
            match step {
                Step::SkipFixed {
                    at,
                    primitive,
                    size,
                    count,
                } => cursor
                    .skip_primitives(*primitive, *size, *count)
                    .map_err(|e| oob(at, e))?,
                Step::Skip(at) => {
                    let (message_type, field) = at.resolve(layout)?;
                    skip_field(layout, message_type, field, cursor)?;
                }
                Step::Read {
                    at,
                    primitive,
                    targets,
                } => read_leaf(*primitive, targets, cursor, out).map_err(|e| oob(at, e))?,
                Step::Elements { at, elements } => {
                    let (message_type, field) = at.resolve(layout)?;
                    run_elements(layout, message_type, field, elements, cursor, out)?;
                }
            }
        }
        Ok(())
    }
}

/// Appends the steps that walk `plan`'s struct up to its last needed field.
fn flatten(
    layout: &MessageLayout,
    plan: &StructPlan,
    steps: &mut Vec<Step>,
) -> Result<(), DecodeError> {
    let message_type = message_type_ref(layout, plan.type_index)?;
    let Some((&last_needed, _)) = plan.fields.last_key_value() else {
        return Ok(());
    };
    for (field_index, field) in message_type.fields.iter().enumerate().take(last_needed + 1) {
        let at = FieldAt {
            type_index: plan.type_index,
            field_index,
        };
        match (plan.fields.get(&field_index), field.kind) {
            (None, _) => skip_steps(layout, at, field, steps, 0)?,
            (Some(FieldAction::Single(ElementAction::Nested(nested))), FieldKind::Message(_)) => {
                flatten(layout, nested, steps)?;
                let walked = nested.fields.last_key_value().map_or(0, |(&i, _)| i + 1);
                skip_fields_from(layout, nested.type_index, walked, steps, 0)?;
            }
            (
                Some(FieldAction::Single(ElementAction::Leaf(leaf))),
                FieldKind::Primitive(primitive),
            ) => steps.push(Step::Read {
                at,
                primitive,
                targets: leaf.targets.clone(),
            }),
            (Some(FieldAction::Elements(elements)), _) => steps.push(Step::Elements {
                at,
                elements: elements.clone(),
            }),
            _ => {
                return Err(DecodeError::UnusableField {
                    type_name: message_type.name.clone(),
                    path: field.name.clone(),
                    reason: "has an inconsistent plan".to_string(),
                })
            }
        }
    }
    Ok(())
}

/// Appends the steps that skip one field: one jump for fixed-size primitives, the fields of a
/// single nested struct one by one, anything else the general way.
fn skip_steps(
    layout: &MessageLayout,
    at: FieldAt,
    field: &FieldDef,
    steps: &mut Vec<Step>,
    depth: usize,
) -> Result<(), DecodeError> {
    let count = match field.array {
        ArrayKind::Single => Some(1),
        ArrayKind::Fixed(n) => Some(n),
        ArrayKind::Dynamic => None,
    };
    match (field.kind, count) {
        (FieldKind::Primitive(primitive), Some(count)) => match primitive.fixed_size() {
            Some(size) => steps.push(Step::SkipFixed {
                at,
                primitive,
                size,
                count,
            }),
            None => steps.push(Step::Skip(at)),
        },
        // Definitions cannot nest themselves (the compiler refuses cycles), but stay bounded.
        (FieldKind::Message(index), Some(1)) if field.array == ArrayKind::Single && depth < 32 => {
            skip_fields_from(layout, index, 0, steps, depth + 1)?
        }
        _ => steps.push(Step::Skip(at)),
    }
    Ok(())
}

/// Appends the steps that skip the fields of type `type_index` from field `from` on.
fn skip_fields_from(
    layout: &MessageLayout,
    type_index: usize,
    from: usize,
    steps: &mut Vec<Step>,
    depth: usize,
) -> Result<(), DecodeError> {
    let message_type = message_type_ref(layout, type_index)?;
    for (field_index, field) in message_type.fields.iter().enumerate().skip(from) {
        let at = FieldAt {
            type_index,
            field_index,
        };
        skip_steps(layout, at, field, steps, depth)?;
    }
    Ok(())
}

/// Compiled numeric field paths for one message type; see [`MessageLayout::compile_paths`].
#[derive(Debug, Clone)]
pub struct FieldExtractor {
    layout: Arc<MessageLayout>,
    /// The plan the program was compiled from, for the test that holds the two together.
    #[cfg(test)]
    plan: StructPlan,
    program: Program,
    paths: Vec<String>,
}

impl MessageLayout {
    /// Compiles dotted field paths (e.g. `header.stamp`, `linear_acceleration.z`,
    /// `pose.covariance[35]`, `header.stamp.sec`) into an extractor. Every path must end at a
    /// number, bool or time (times give seconds; `.sec`/`.nsec` give the parts exactly).
    pub fn compile_paths(self: &Arc<Self>, paths: &[&str]) -> Result<FieldExtractor, DecodeError> {
        let mut plan = StructPlan::new(0);
        for (slot, path) in paths.iter().enumerate() {
            insert_path(self, &mut plan, path, slot)?;
        }
        Ok(FieldExtractor {
            layout: Arc::clone(self),
            program: Program::compile(self, &plan)?,
            #[cfg(test)]
            plan,
            paths: paths.iter().map(|p| p.to_string()).collect(),
        })
    }

    /// `header.stamp` in nanoseconds when the first field is a `std_msgs/Header`; None when the
    /// message has no header or the stamp is zero (the caller then uses the log time).
    pub fn header_stamp_ns(
        &self,
        data: &[u8],
        encoding: MessageEncoding,
    ) -> Result<Option<u64>, DecodeError> {
        let Some(program) = &self.stamp_plan else {
            return Ok(None);
        };
        let mut parts = [0.0f64; 2];
        let mut cursor = Cursor::new(data, encoding, self.type_name())?;
        program.run(self, &mut cursor, &mut parts)?;
        let (sec, nsec) = (parts[0], parts[1]);
        if sec < 0.0 || nsec < 0.0 || (sec == 0.0 && nsec == 0.0) {
            return Ok(None);
        }
        // Both parts are integers below 2^53, so the f64 round trip is exact.
        Ok(Some(
            (sec as u64)
                .saturating_mul(1_000_000_000)
                .saturating_add(nsec as u64),
        ))
    }
}

impl FieldExtractor {
    /// Reads the compiled fields into `out` (resized to one slot per path, in path order). A path
    /// that indexes past the end of a variable-length array yields NaN.
    pub fn extract(
        &self,
        data: &[u8],
        encoding: MessageEncoding,
        out: &mut Vec<f64>,
    ) -> Result<(), DecodeError> {
        out.clear();
        out.resize(self.paths.len(), f64::NAN);
        let mut cursor = Cursor::new(data, encoding, self.layout.type_name())?;
        self.program.run(&self.layout, &mut cursor, out)
    }

    /// [`Self::extract`] through the plan's interpreter instead of the flat program.
    #[cfg(test)]
    pub(crate) fn extract_by_plan(
        &self,
        data: &[u8],
        encoding: MessageEncoding,
        out: &mut Vec<f64>,
    ) -> Result<(), DecodeError> {
        out.clear();
        out.resize(self.paths.len(), f64::NAN);
        let mut cursor = Cursor::new(data, encoding, self.layout.type_name())?;
        run_struct(&self.layout, &self.plan, &mut cursor, out)
    }

    /// The paths, in output order.
    pub fn paths(&self) -> &[String] {
        &self.paths
    }

    pub fn layout(&self) -> &Arc<MessageLayout> {
        &self.layout
    }
}

fn field_names(message_type: &MessageType) -> String {
    message_type
        .fields
        .iter()
        .map(|f| f.name.as_str())
        .collect::<Vec<_>>()
        .join(", ")
}

fn insert_path(
    layout: &MessageLayout,
    root: &mut StructPlan,
    path: &str,
    slot: usize,
) -> Result<(), DecodeError> {
    let root_name = layout.type_name().to_string();
    let segments: Vec<&str> = path.split('.').collect();
    let mut plan = root;
    let mut position = 0;
    while position < segments.len() {
        let segment = segments[position];
        let message_type = message_type_ref(layout, plan.type_index)?;
        let no_such_field = || DecodeError::NoSuchField {
            type_name: message_type.name.clone(),
            path: path.to_string(),
            available: field_names(message_type),
        };
        let (name, mut indices) = split_indices(segment).ok_or_else(no_such_field)?;
        let (field_index, field) = message_type
            .fields
            .iter()
            .enumerate()
            .find(|(_, f)| f.name == name)
            .ok_or_else(no_such_field)?;
        // `covariance.4` is accepted as well as `covariance[4]`.
        let is_array = field.array != ArrayKind::Single;
        if is_array && indices.is_empty() {
            if let Some(index) = segments
                .get(position + 1)
                .and_then(|s| s.parse::<usize>().ok())
            {
                indices.push(index);
                position += 1;
            }
        }
        let unusable = |reason: String| DecodeError::UnusableField {
            type_name: root_name.clone(),
            path: path.to_string(),
            reason,
        };
        let element_index = match (is_array, indices.as_slice()) {
            (false, []) => None,
            (true, [index]) => {
                if let ArrayKind::Fixed(n) = field.array {
                    if *index >= n {
                        return Err(unusable(format!(
                            "indexes element {index} of an array of {n}"
                        )));
                    }
                }
                Some(*index)
            }
            (true, []) => {
                return Err(unusable(
                    "is an array; pick an element like name[0]".to_string(),
                ))
            }
            _ => {
                return Err(unusable(
                    "has the wrong number of [index] suffixes".to_string(),
                ))
            }
        };
        position += 1;
        let rest = &segments[position..];
        let action_slot: &mut ElementAction = match element_index {
            None => {
                let entry = plan
                    .fields
                    .entry(field_index)
                    .or_insert_with(|| FieldAction::Single(empty_action(field.kind)));
                match entry {
                    FieldAction::Single(action) => action,
                    FieldAction::Elements(_) => {
                        return Err(unusable("mixes array and scalar access".to_string()))
                    }
                }
            }
            Some(index) => {
                let entry = plan
                    .fields
                    .entry(field_index)
                    .or_insert_with(|| FieldAction::Elements(BTreeMap::new()));
                match entry {
                    FieldAction::Elements(elements) => elements
                        .entry(index)
                        .or_insert_with(|| empty_action(field.kind)),
                    FieldAction::Single(_) => {
                        return Err(unusable("mixes array and scalar access".to_string()))
                    }
                }
            }
        };
        match (field.kind, action_slot) {
            (FieldKind::Message(_), ElementAction::Nested(nested)) => {
                if rest.is_empty() {
                    let nested_type = message_type_ref(layout, nested.type_index)?;
                    return Err(unusable(format!(
                        "is a message of type {}; name one of its fields: {}",
                        nested_type.name,
                        field_names(nested_type)
                    )));
                }
                plan = nested;
            }
            (FieldKind::Primitive(primitive), ElementAction::Leaf(leaf)) => {
                let part = match (rest, primitive.is_time()) {
                    ([], _) => Part::Whole,
                    (["sec" | "secs"], true) => Part::Seconds,
                    (["nsec" | "nsecs" | "nanosec"], true) => Part::Nanoseconds,
                    (_, true) => {
                        return Err(unusable(
                            "is a time; only .sec and .nsec lie below it".to_string(),
                        ))
                    }
                    (_, false) => {
                        return Err(unusable(format!(
                            "is a primitive {primitive:?} with no fields below it"
                        )))
                    }
                };
                if matches!(primitive, Primitive::String | Primitive::WString) {
                    return Err(unusable("is a string, not a number".to_string()));
                }
                leaf.targets.push((part, slot));
                return Ok(());
            }
            _ => return Err(unusable("has an inconsistent plan".to_string())),
        }
    }
    Err(DecodeError::NoSuchField {
        type_name: root_name,
        path: path.to_string(),
        available: field_names(layout.root()),
    })
}

fn empty_action(kind: FieldKind) -> ElementAction {
    match kind {
        FieldKind::Primitive(_) => ElementAction::Leaf(Leaf::default()),
        FieldKind::Message(index) => ElementAction::Nested(StructPlan::new(index)),
    }
}

fn run_struct(
    layout: &MessageLayout,
    plan: &StructPlan,
    cursor: &mut Cursor<'_>,
    out: &mut [f64],
) -> Result<(), DecodeError> {
    let message_type = message_type_ref(layout, plan.type_index)?;
    let Some((&last_needed, _)) = plan.fields.last_key_value() else {
        return Ok(());
    };
    let mut actions = plan.fields.iter().peekable();
    for (field_index, field) in message_type.fields.iter().enumerate().take(last_needed + 1) {
        let action = match actions.peek() {
            Some((&index, _)) if index == field_index => actions.next().map(|(_, a)| a),
            _ => None,
        };
        match action {
            None => skip_field(layout, message_type, field, cursor)?,
            Some(FieldAction::Single(element)) => {
                run_element(layout, message_type, field, element, cursor, out)?
            }
            Some(FieldAction::Elements(elements)) => {
                run_elements(layout, message_type, field, elements, cursor, out)?
            }
        }
    }
    Ok(())
}

/// Reads the chosen elements of an array field and skips the others.
fn run_elements(
    layout: &MessageLayout,
    message_type: &MessageType,
    field: &FieldDef,
    elements: &BTreeMap<usize, ElementAction>,
    cursor: &mut Cursor<'_>,
    out: &mut [f64],
) -> Result<(), DecodeError> {
    let count = element_count(layout, cursor, message_type, field)?;
    let mut next_index = 0;
    for (&index, element) in elements {
        if index >= count {
            break;
        }
        skip_elements(layout, message_type, field, cursor, index - next_index)?;
        run_element(layout, message_type, field, element, cursor, out)?;
        next_index = index + 1;
    }
    skip_elements(
        layout,
        message_type,
        field,
        cursor,
        count.saturating_sub(next_index),
    )
}

fn run_element(
    layout: &MessageLayout,
    message_type: &MessageType,
    field: &super::msgdef::FieldDef,
    action: &ElementAction,
    cursor: &mut Cursor<'_>,
    out: &mut [f64],
) -> Result<(), DecodeError> {
    let len = cursor.len();
    match (action, field.kind) {
        (ElementAction::Nested(plan), FieldKind::Message(_)) => {
            // Walk the needed prefix, then skip the rest of the nested struct to stay in step.
            let nested_type = message_type_ref(layout, plan.type_index)?;
            run_struct(layout, plan, cursor, out)?;
            let walked = plan.fields.last_key_value().map_or(0, |(&i, _)| i + 1);
            for nested_field in nested_type.fields.iter().skip(walked) {
                skip_field(layout, nested_type, nested_field, cursor)?;
            }
            Ok(())
        }
        (ElementAction::Leaf(leaf), FieldKind::Primitive(primitive)) => {
            read_leaf(primitive, &leaf.targets, cursor, out)
                .map_err(|e| out_of_bounds(e, message_type, field, len))
        }
        _ => Err(DecodeError::UnusableField {
            type_name: message_type.name.clone(),
            path: field.name.clone(),
            reason: "has an inconsistent plan".to_string(),
        }),
    }
}

/// Reads one primitive into its output slots (times as seconds, or as their parts).
fn read_leaf(
    primitive: Primitive,
    targets: &[(Part, usize)],
    cursor: &mut Cursor<'_>,
    out: &mut [f64],
) -> Result<(), OutOfBounds> {
    if primitive.is_time() {
        let (sec, nsec) = cursor.time(primitive)?;
        for &(part, slot) in targets {
            let number = match part {
                Part::Whole => sec as f64 + nsec as f64 * 1e-9,
                Part::Seconds => sec as f64,
                Part::Nanoseconds => nsec as f64,
            };
            if let Some(target) = out.get_mut(slot) {
                *target = number;
            }
        }
    } else {
        let number = cursor.number(primitive)?;
        for &(_, slot) in targets {
            if let Some(target) = out.get_mut(slot) {
                *target = number;
            }
        }
    }
    Ok(())
}

/// Plan reading `header.stamp.sec` into slot 0 and `.nsec` into slot 1, if the first field is a
/// Header with a time `stamp`.
pub(crate) fn header_stamp_plan(layout: &MessageLayout) -> Option<Program> {
    let first = layout.types.first()?.fields.first()?;
    let FieldKind::Message(header_index) = first.kind else {
        return None;
    };
    let header_type = layout.types.get(header_index)?;
    if first.name != "header"
        || first.array != ArrayKind::Single
        || header_type.name != "std_msgs/Header"
    {
        return None;
    }
    let stamp_index = header_type.fields.iter().position(|f| {
        f.name == "stamp" && matches!(f.kind, FieldKind::Primitive(p) if p.is_time())
    })?;
    let leaf = Leaf {
        targets: vec![(Part::Seconds, 0), (Part::Nanoseconds, 1)],
    };
    let mut header_plan = StructPlan::new(header_index);
    header_plan
        .fields
        .insert(stamp_index, FieldAction::Single(ElementAction::Leaf(leaf)));
    let mut root = StructPlan::new(0);
    root.fields
        .insert(0, FieldAction::Single(ElementAction::Nested(header_plan)));
    Program::compile(layout, &root).ok()
}

/// The parts of a `sensor_msgs/Image` or `sensor_msgs/CompressedImage` a pipeline needs.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageView<'a> {
    /// Pixel rows (raw images) or the compressed file bytes (JPEG/PNG).
    pub data: &'a [u8],
    pub width: Option<u32>,
    pub height: Option<u32>,
    /// Bytes per row (raw images).
    pub step: Option<u32>,
    /// Pixel encoding of raw images, e.g. `bgr8`.
    pub encoding: Option<&'a str>,
    /// Format of compressed images, e.g. `jpeg` or `bgr8; jpeg compressed bgr8`.
    pub format: Option<&'a str>,
    pub stamp_ns: Option<u64>,
}

/// Decodes an image-like message: any type with a `uint8[]` field named `data`.
pub fn image_view<'a>(
    layout: &'a MessageLayout,
    data: &'a [u8],
    encoding: MessageEncoding,
) -> Result<ImageView<'a>, DecodeError> {
    let tree = decode(layout, data, encoding)?;
    let pixels = tree
        .get_path("data")
        .and_then(Value::as_bytes)
        .ok_or_else(|| DecodeError::UnusableField {
            type_name: layout.type_name().to_string(),
            path: "data".to_string(),
            reason: format!(
                "is missing or not a uint8[] array (fields: {})",
                field_names(layout.root())
            ),
        })?;
    let as_u32 = |name: &str| {
        tree.get_path(name)
            .and_then(Value::as_i64)
            .and_then(|v| u32::try_from(v).ok())
    };
    let stamp_ns = match tree.get_path("header.stamp").and_then(Value::as_time_ns) {
        Some(ns) if ns > 0 => u64::try_from(ns).ok(),
        _ => None,
    };
    Ok(ImageView {
        data: pixels,
        width: as_u32("width"),
        height: as_u32("height"),
        step: as_u32("step"),
        encoding: tree.get_path("encoding").and_then(Value::as_str),
        format: tree.get_path("format").and_then(Value::as_str),
        stamp_ns,
    })
}

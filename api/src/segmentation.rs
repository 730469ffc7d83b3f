//! Freespace segmentation (the paper's Task 3, SPEC §9) over HTTP: `GET
//! /v1/segmentation/models` lists the store's evaluated segmentation models with their
//! `metrics.json`, and `GET /v1/segmentation/{model}/examples/{sequence}/{name}/{kind}` answers
//! one published example's input image, true mask or predicted mask as the PNG `mcrl segment
//! eval` wrote into `segmentation/model=<id>/`. Only the store is read: the dataset folder the
//! model was evaluated on is not known to the server, which is why eval copies the examples.

use std::path::{Path as FsPath, PathBuf};

use axum::extract::{Path, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use axum::Json;
use mcrl_store::{check_name, rel, NameKind, Store};

use crate::error::ApiError;
use crate::requests::ExamplePicture;
use crate::responses::{
    Binary, SegmentationExample, SegmentationMetrics, SegmentationModel, SegmentationModels,
};
use crate::state::AppState;
use crate::util::blocking;

/// The folders `mcrl segment eval` writes (mcrl-segment's `SegFolder`, which needs libtorch
/// and so is not a dependency here).
const METRICS: &str = "metrics.json";
const EXAMPLES: &str = "examples";
const PREDICTIONS: &str = "predictions";

/// The file of `picture` in the model folder: the input and true mask under `examples/`
/// (gt_image's `_fillcolor` convention), the predicted mask under `predictions/`.
fn picture_file(
    picture: ExamplePicture,
    model_dir: &FsPath,
    sequence: &str,
    name: &str,
) -> PathBuf {
    let (folder, file) = match picture {
        ExamplePicture::Image => (EXAMPLES, format!("{name}.png")),
        ExamplePicture::Truth => (EXAMPLES, format!("{name}_fillcolor.png")),
        ExamplePicture::Prediction => (PREDICTIONS, format!("{name}.png")),
    };
    model_dir.join(folder).join(sequence).join(file)
}

/// [`check_name`]'s rule as the path parameters' `pattern`, so that what the description calls
/// valid the handler accepts (its unit test holds the two together).
const PLAIN_NAME: &str = "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}$";

/// A path segment that must be a plain name, so that it cannot leave the model folder.
fn plain(what: &str, value: &str) -> Result<(), ApiError> {
    check_name(NameKind::Model, value).map_err(|_| {
        ApiError::bad(format!(
            "the {what} {value:?} must be a plain name of letters, digits, '_', '-' or '.', \
             not starting with '.' ({PLAIN_NAME})"
        ))
    })
}

/// The sorted names of the sub-folders (or, with `suffix`, of the files ending in it,
/// without it) of `dir`; none when it does not exist.
fn names_in(dir: &FsPath, suffix: Option<&str>) -> Result<Vec<String>, ApiError> {
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Vec::new()),
        Err(e) => {
            return Err(ApiError::Store(format!(
                "{} cannot be listed: {e}",
                dir.display()
            )))
        }
    };
    let mut out: Vec<String> = entries
        .filter_map(Result::ok)
        .filter_map(|e| {
            let name = e.file_name().into_string().ok()?;
            match suffix {
                None => e.path().is_dir().then_some(name),
                Some(s) => name.strip_suffix(s).map(str::to_string),
            }
        })
        .collect();
    out.sort();
    Ok(out)
}

/// The examples of a model folder: each `examples/<sequence>/<name>.png` that has its true mask.
fn examples_of(model_dir: &FsPath) -> Result<Vec<SegmentationExample>, ApiError> {
    let root = model_dir.join(EXAMPLES);
    let mut out = Vec::new();
    for sequence in names_in(&root, None)? {
        if plain("sequence", &sequence).is_err() {
            continue;
        }
        for name in names_in(&root.join(&sequence), Some(".png"))? {
            let truth = picture_file(ExamplePicture::Truth, model_dir, &sequence, &name);
            if plain("image name", &name).is_ok()
                && !name.ends_with("_fillcolor")
                && truth.is_file()
            {
                out.push(SegmentationExample {
                    sequence: sequence.clone(),
                    name,
                });
            }
        }
    }
    Ok(out)
}

/// Every `segmentation/model=<id>/` with a readable `metrics.json`; models not yet evaluated
/// (or whose metrics do not parse) are left out.
fn list(root: &FsPath) -> Result<SegmentationModels, ApiError> {
    let store = Store::at(root);
    let mut models = Vec::new();
    for folder in names_in(&root.join("segmentation"), None)? {
        let Some(id) = rel::partition_value(&folder, "model") else {
            continue;
        };
        if plain("model id", id).is_err() {
            continue;
        }
        let dir = store.segmentation_dir(id);
        let Ok(text) = std::fs::read_to_string(dir.join(METRICS)) else {
            continue;
        };
        let Ok(metrics) = serde_json::from_str::<SegmentationMetrics>(&text) else {
            tracing::warn!(
                model = id,
                "segmentation metrics.json does not parse; left out"
            );
            continue;
        };
        models.push(SegmentationModel {
            id: id.to_string(),
            metrics,
            examples: examples_of(&dir)?,
        });
    }
    Ok(SegmentationModels { models })
}

/// `GET /v1/segmentation/models`.
#[utoipa::path(
    get,
    path = "/v1/segmentation/models",
    summary = "The store's freespace segmentation models (the paper's Task 3, Table 3)",
    description = "Each evaluated model (`mcrl segment eval`) with accuracy, precision, recall, F-score and IoU of the traversable class on its testing split, and the test images published with it.",
    responses((status = 200, description = "The segmentation models", body = SegmentationModels)),
)]
pub async fn list_models(State(st): State<AppState>) -> Result<Json<SegmentationModels>, ApiError> {
    let store = st.cfg.store.clone();
    Ok(Json(blocking(move || list(&store)).await?))
}

/// `GET /v1/segmentation/{model}/examples/{sequence}/{name}/{kind}`.
#[utoipa::path(
    get,
    path = "/v1/segmentation/{model}/examples/{sequence}/{name}/{kind}",
    summary = "A segmentation example's input image, true mask or predicted mask (PNG)",
    description = "Masks are white where the ground is traversable, black elsewhere (ORFD's gt_image convention). The examples of a model are listed by /v1/segmentation/models.",
    params(
        ("model" = String, Path, pattern = "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}$", description = "a segmentation model id"),
        ("sequence" = String, Path, pattern = "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}$", description = "the test sequence"),
        ("name" = String, Path, pattern = "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}$", description = "the image's name (without .png)"),
        ("kind" = ExamplePicture, Path, description = "the input image, its true mask or the predicted mask"),
    ),
    responses(
        (status = 200, description = "The PNG", content((Binary = "image/png"))),
    ),
)]
pub async fn get_example(
    State(st): State<AppState>,
    Path((model, sequence, name, kind)): Path<(String, String, String, String)>,
) -> Result<Response, ApiError> {
    plain("model id", &model)?;
    plain("sequence", &sequence)?;
    plain("image name", &name)?;
    let picture = ExamplePicture::parse(&kind)?;
    let model_dir = Store::at(&st.cfg.store).segmentation_dir(&model);
    if !model_dir.join(METRICS).is_file() {
        return Err(ApiError::NotFound(format!(
            "no evaluated segmentation model {model:?} in the store (mcrl segment eval --model-id {model})"
        )));
    }
    let file = picture_file(picture, &model_dir, &sequence, &name);
    let _permit = st.limits.download.enter()?;
    let bytes = blocking(move || match std::fs::read(&file) {
        Ok(b) => Ok(Some(b)),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(ApiError::Store(format!(
            "{} cannot be read: {e}",
            file.display()
        ))),
    })
    .await?
    .ok_or_else(|| {
        ApiError::NotFound(format!(
            "segmentation model {model:?} has no {kind} of example {sequence}/{name}"
        ))
    })?;
    Ok((
        [(header::CONTENT_TYPE, HeaderValue::from_static("image/png"))],
        bytes,
    )
        .into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(path: &FsPath, bytes: &[u8]) {
        std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
        std::fs::write(path, bytes).expect("write");
    }

    #[test]
    fn lists_evaluated_models_with_their_examples() {
        let dir = tempfile::tempdir().expect("tempdir");
        let m = dir.path().join("segmentation/model=seg1");
        write(
            &m.join(METRICS),
            br#"{"accuracy":0.9,"precision":0.8,"recall":0.7,"f_score":0.75,"iou":0.6,"images":4,"extra":1}"#,
        );
        write(&m.join("examples/seq/b.png"), b"x");
        write(&m.join("examples/seq/b_fillcolor.png"), b"y");
        write(&m.join("examples/seq/a.png"), b"no truth beside it");
        // Trained but not evaluated: left out.
        write(
            &dir.path().join("segmentation/model=seg2/config.json"),
            b"{}",
        );
        let listed = list(dir.path()).expect("list");
        assert_eq!(listed.models.len(), 1);
        let only = &listed.models[0];
        assert_eq!(only.id, "seg1");
        assert_eq!(only.metrics.iou, 0.6);
        let names: Vec<_> = only
            .examples
            .iter()
            .map(|e| (&*e.sequence, &*e.name))
            .collect();
        assert_eq!(names, [("seq", "b")]);
        assert!(list(&dir.path().join("missing"))
            .expect("empty")
            .models
            .is_empty());
    }

    #[test]
    fn names_that_could_leave_the_folder_are_refused() {
        for bad in ["..", ".", "a/b", "", "a\\b"] {
            let e = plain("sequence", bad).expect_err(bad);
            assert_eq!(e.status(), axum::http::StatusCode::BAD_REQUEST, "{bad}");
        }
        assert!(plain("sequence", "y0613_1242").is_ok());
        assert_eq!(
            ExamplePicture::parse("mask")
                .map(|_| ())
                .unwrap_err()
                .status(),
            axum::http::StatusCode::BAD_REQUEST
        );
    }

    /// A tiny matcher for exactly [`PLAIN_NAME`]'s shape: first character, then up to 199 more.
    fn matches_pattern(value: &str) -> bool {
        let first = |c: char| c.is_ascii_alphanumeric() || matches!(c, '_' | '-');
        let rest = |c: char| first(c) || c == '.';
        let mut chars = value.chars();
        chars.next().is_some_and(first) && value.chars().count() <= 200 && chars.all(rest)
    }

    #[test]
    fn the_described_pattern_is_check_names_rule() {
        assert_eq!(PLAIN_NAME, "^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,199}$");
        let long = "a".repeat(200);
        let too_long = "a".repeat(201);
        for v in [
            "a", "a.b", "-x", "_", ".a", "", "a/b", "é", "a b", &long, &too_long, "a=b",
        ] {
            assert_eq!(
                matches_pattern(v),
                plain("name", v).is_ok(),
                "{v:?}: the description and the handler disagree"
            );
        }
    }
}

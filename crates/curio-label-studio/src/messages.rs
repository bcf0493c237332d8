//! The JSON Label Studio sends (tasks, webhook events) and the predictions it is sent back.

use serde_json::{json, Value};

use crate::labeling::{ImageField, Interface};
use crate::ProtocolError;

/// A task as `/predict` and webhooks carry it: its id and its data.
#[derive(Debug, Clone, PartialEq)]
pub struct Task {
    /// Label Studio's task id.
    pub id: u64,
    /// Where its images are, in order, as the task's data gives them (URLs or paths).
    pub images: Vec<String>,
}

impl Task {
    /// Read a task object's id and, through the labeling config, its images.
    pub fn parse(v: &Value, ui: &Interface) -> Result<Self, ProtocolError> {
        let id = v
            .get("id")
            .and_then(Value::as_u64)
            .ok_or_else(|| ProtocolError::Body("a task without a numeric `id`".into()))?;
        let data = v
            .get("data")
            .ok_or_else(|| ProtocolError::Body(format!("task {id} has no `data`")))?;
        let missing = |f: &str, what: &str| {
            ProtocolError::Body(format!(
                "task {id}: data.{f} is missing or not {what} (the labeling config's <Image> reads ${f})"
            ))
        };
        let images = match &ui.images {
            ImageField::One(f) => vec![data
                .get(f)
                .and_then(Value::as_str)
                .ok_or_else(|| missing(f, "a string"))?
                .to_string()],
            ImageField::List(f) => data
                .get(f)
                .and_then(Value::as_array)
                .and_then(|a| {
                    a.iter()
                        .map(|x| x.as_str().map(str::to_string))
                        .collect::<Option<Vec<_>>>()
                })
                .filter(|a| !a.is_empty())
                .ok_or_else(|| missing(f, "a non-empty list of strings"))?,
        };
        Ok(Self { id, images })
    }
}

/// What an annotation says about its task.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Answer {
    /// One class name.
    Label(String),
    /// The annotator skipped the task (`was_cancelled`).
    Skipped,
    /// The annotation has no choice in Curio's `Choices`.
    NoChoice,
    /// Several choices (a `choice="multiple"` control): Curio learns one class per object.
    Several(Vec<String>),
}

/// An annotation event (`ANNOTATION_CREATED` or `ANNOTATION_UPDATED`).
#[derive(Debug, Clone, PartialEq)]
pub struct Annotation {
    /// The annotation's id.
    pub id: u64,
    /// Its task's id.
    pub task: u64,
    /// What it says.
    pub answer: Answer,
}

/// A webhook delivery.
#[derive(Debug, Clone, PartialEq)]
pub enum Event {
    /// An annotation was created or updated: `updated` tells which.
    Annotation {
        /// The annotation.
        annotation: Annotation,
        /// `ANNOTATION_UPDATED`.
        updated: bool,
        /// The task as the event carries it, when it does.
        task: Option<Value>,
    },
    /// Any other action (Curio learns nothing from it).
    Other(String),
}

impl Event {
    /// A webhook body's action, and whether it is one Curio learns from (an annotation created
    /// or updated: only then is the labeling config needed to read it).
    pub fn action(v: &Value) -> Result<(&str, bool), ProtocolError> {
        let action = v
            .get("action")
            .and_then(Value::as_str)
            .ok_or_else(|| ProtocolError::Body("a webhook body without `action`".into()))?;
        Ok((
            action,
            matches!(action, "ANNOTATION_CREATED" | "ANNOTATION_UPDATED"),
        ))
    }

    /// Read a webhook body; the answer is read through the labeling config's `Choices`.
    pub fn parse(v: &Value, ui: &Interface) -> Result<Self, ProtocolError> {
        let (action, learns) = Self::action(v)?;
        if !learns {
            return Ok(Event::Other(action.to_string()));
        }
        let updated = action == "ANNOTATION_UPDATED";
        let a = v
            .get("annotation")
            .ok_or_else(|| ProtocolError::Body(format!("{action} without `annotation`")))?;
        let id = a
            .get("id")
            .and_then(Value::as_u64)
            .ok_or_else(|| ProtocolError::Body(format!("{action}: annotation without an `id`")))?;
        let task = a
            .get("task")
            .and_then(|t| t.as_u64().or_else(|| t.get("id").and_then(Value::as_u64)))
            .or_else(|| {
                v.get("task")
                    .and_then(|t| t.get("id"))
                    .and_then(Value::as_u64)
            })
            .ok_or_else(|| ProtocolError::Body(format!("annotation {id}: no task id")))?;
        let answer = if a.get("was_cancelled").and_then(Value::as_bool) == Some(true) {
            Answer::Skipped
        } else {
            choice_of(a.get("result"), ui)
        };
        Ok(Event::Annotation {
            annotation: Annotation { id, task, answer },
            updated,
            task: v.get("task").cloned(),
        })
    }
}

fn choice_of(result: Option<&Value>, ui: &Interface) -> Answer {
    let mut picked: Vec<String> = result
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
        .filter(|r| r.get("from_name").and_then(Value::as_str) == Some(ui.from_name.as_str()))
        .filter_map(|r| r.get("value")?.get("choices")?.as_array().cloned())
        .flatten()
        .filter_map(|c| c.as_str().map(|s| s.trim().to_string()))
        .filter(|c| !c.is_empty())
        .collect();
    picked.dedup();
    match picked.len() {
        0 => Answer::NoChoice,
        1 => Answer::Label(picked.remove(0)),
        _ => Answer::Several(picked),
    }
}

/// One task's prediction: the learner's guess (when it has one) with its probability, and the
/// ordering `score` (lower = asked about first).
pub fn prediction(
    ui: &Interface,
    guess: Option<(&str, f64)>,
    score: f64,
    model_version: &str,
) -> Value {
    let result: Vec<Value> = guess
        .map(|(name, p)| {
            json!({
                "from_name": ui.from_name,
                "to_name": ui.to_name,
                "type": "choices",
                "value": { "choices": [name] },
                "score": p,
            })
        })
        .into_iter()
        .collect();
    json!({ "result": result, "score": score, "model_version": model_version })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ui(list: bool) -> Interface {
        Interface {
            from_name: "label".into(),
            to_name: "img".into(),
            images: if list {
                ImageField::List("images".into())
            } else {
                ImageField::One("image".into())
            },
            choices: vec!["cup".into()],
        }
    }

    #[test]
    fn tasks_give_their_images_through_the_config() {
        let t = Task::parse(
            &json!({"id": 7, "data": {"image": "/data/upload/1/a.png"}}),
            &ui(false),
        );
        assert_eq!(t.unwrap().images, vec!["/data/upload/1/a.png".to_string()]);
        let t = Task::parse(&json!({"id": 8, "data": {"images": ["a", "b"]}}), &ui(true)).unwrap();
        assert_eq!((t.id, t.images.len()), (8, 2));
        for bad in [
            json!({"data": {"image": "a"}}),
            json!({"id": 1}),
            json!({"id": 1, "data": {"img": "a"}}),
            json!({"id": 1, "data": {"image": 3}}),
        ] {
            let e = Task::parse(&bad, &ui(false)).unwrap_err().to_string();
            assert!(e.contains("id") || e.contains("data"), "{bad}: {e}");
        }
        let e = Task::parse(&json!({"id": 2, "data": {"images": []}}), &ui(true)).unwrap_err();
        assert!(e.to_string().contains("data.images"), "{e}");
    }

    #[test]
    fn annotations_say_a_label_a_skip_or_nothing_learnable() {
        let ev = |a: Value| {
            Event::parse(
                &json!({"action": "ANNOTATION_CREATED", "annotation": a}),
                &ui(false),
            )
            .unwrap()
        };
        let answer = |a: Value| match ev(a) {
            Event::Annotation { annotation, .. } => annotation.answer,
            other => panic!("{other:?}"),
        };
        let res = |from: &str, c: Value| json!([{"from_name": from, "to_name": "img", "type": "choices", "value": {"choices": c}}]);
        assert_eq!(
            answer(json!({"id": 1, "task": 3, "result": res("label", json!(["cup"]))})),
            Answer::Label("cup".into())
        );
        assert_eq!(
            answer(json!({"id": 1, "task": 3, "was_cancelled": true, "result": []})),
            Answer::Skipped
        );
        assert_eq!(
            answer(json!({"id": 1, "task": 3, "result": res("other", json!(["cup"]))})),
            Answer::NoChoice
        );
        assert_eq!(
            answer(json!({"id": 1, "task": 3, "result": res("label", json!(["a", "b"]))})),
            Answer::Several(vec!["a".into(), "b".into()])
        );
        let other = Event::parse(&json!({"action": "PROJECT_UPDATED"}), &ui(false)).unwrap();
        assert_eq!(other, Event::Other("PROJECT_UPDATED".into()));
        assert!(Event::parse(&json!({"annotation": {}}), &ui(false)).is_err());
    }

    #[test]
    fn a_prediction_without_a_guess_has_an_empty_result() {
        let p = prediction(&ui(false), None, 0.25, "v1");
        assert_eq!(p["result"], json!([]));
        assert_eq!(p["score"], json!(0.25));
        let p = prediction(&ui(false), Some(("cup", 0.9)), 0.5, "v1");
        assert_eq!(p["result"][0]["value"]["choices"], json!(["cup"]));
        assert_eq!(p["result"][0]["from_name"], json!("label"));
    }
}

//! A project's labeling config (Label Studio's XML): the `Choices` control Curio answers and
//! the `Image` it labels.

use crate::ProtocolError;

/// Where a task keeps its images.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum ImageField {
    /// `<Image value="$image">`: one image, `task.data.image`.
    One(String),
    /// `<Image valueList="$images">`: several images of one object, `task.data.images`.
    List(String),
}

/// The part of a labeling config Curio works with.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Interface {
    /// The `Choices` control's `name` (a result's `from_name`).
    pub from_name: String,
    /// The `Image`'s `name` (a result's `to_name`).
    pub to_name: String,
    /// The task data field holding the image(s).
    pub images: ImageField,
    /// The choices as results carry them (a `Choice`'s `alias`, else its `value`), in order.
    pub choices: Vec<String>,
}

fn variable(v: &str, attr: &str, image: &str) -> Result<String, ProtocolError> {
    v.strip_prefix('$')
        .filter(|s| !s.is_empty())
        .map(str::to_string)
        .ok_or_else(|| {
            ProtocolError::LabelingConfig(format!(
                "<Image name=\"{image}\" {attr}=\"{v}\">: expected a task field such as \"$image\""
            ))
        })
}

impl Interface {
    /// Read the first `Choices` whose `toName` names an `Image` (one image or a `valueList`).
    /// A config without one is refused, saying what it has instead.
    pub fn parse(xml: &str) -> Result<Self, ProtocolError> {
        let doc = roxmltree::Document::parse(xml)
            .map_err(|e| ProtocolError::LabelingConfig(format!("not valid XML: {e}")))?;
        let mut images = Vec::new();
        let mut controls = Vec::new();
        for n in doc.descendants().filter(|n| n.is_element()) {
            match n.tag_name().name() {
                "Image" => images.push(n),
                "Choices" => controls.push(n),
                _ => {}
            }
        }
        for c in &controls {
            let Some(name) = c.attribute("name") else {
                continue;
            };
            let targets = c.attribute("toName").unwrap_or("");
            let Some(img) = targets.split(',').map(str::trim).find_map(|t| {
                images
                    .iter()
                    .find(|i| i.attribute("name") == Some(t) && !t.is_empty())
            }) else {
                continue;
            };
            let image = img.attribute("name").unwrap_or_default();
            let field = match (img.attribute("valueList"), img.attribute("value")) {
                (Some(v), _) => ImageField::List(variable(v, "valueList", image)?),
                (None, Some(v)) => ImageField::One(variable(v, "value", image)?),
                (None, None) => {
                    return Err(ProtocolError::LabelingConfig(format!(
                        "<Image name=\"{image}\"> has neither value=\"$field\" nor valueList=\"$field\""
                    )))
                }
            };
            let choices = c
                .children()
                .filter(|k| k.is_element() && k.tag_name().name() == "Choice")
                .filter_map(|k| k.attribute("alias").or(k.attribute("value")))
                .map(str::to_string)
                .collect();
            return Ok(Self {
                from_name: name.to_string(),
                to_name: image.to_string(),
                images: field,
                choices,
            });
        }
        let found = if controls.is_empty() {
            "it has no <Choices>".to_string()
        } else if images.is_empty() {
            "it has no <Image>".to_string()
        } else {
            let over: Vec<String> = controls
                .iter()
                .map(|c| format!("toName=\"{}\"", c.attribute("toName").unwrap_or("")))
                .collect();
            format!(
                "its <Choices> ({}) name no <Image> (names: {})",
                over.join(", "),
                images
                    .iter()
                    .filter_map(|i| i.attribute("name"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        };
        Err(ProtocolError::LabelingConfig(format!(
            "Curio needs a <Choices> over an <Image> (image classification); {found}"
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn one_image_and_an_image_list_are_read() {
        let one = Interface::parse(
            r#"<View><Image name="img" value="$image"/>
               <Choices name="label" toName="img" choice="single">
                 <Choice value="cup"/><Choice value="Apple" alias="apple"/>
               </Choices></View>"#,
        )
        .unwrap();
        assert_eq!(
            one,
            Interface {
                from_name: "label".into(),
                to_name: "img".into(),
                images: ImageField::One("image".into()),
                choices: vec!["cup".into(), "apple".into()],
            }
        );
        let list = Interface::parse(
            r#"<View><Text name="t" value="$text"/><Choices name="x" toName="t"/>
               <Image name="views" valueList="$images"/>
               <Choices name="object" toName="t,views"><Choice value="pear"/></Choices></View>"#,
        )
        .unwrap();
        assert_eq!(list.from_name, "object");
        assert_eq!(list.images, ImageField::List("images".into()));
        assert_eq!(list.choices, vec!["pear".to_string()]);
    }

    #[test]
    fn a_config_without_choices_over_an_image_is_refused_saying_what_it_has() {
        for (xml, says) in [
            (
                r#"<View><Image name="i" value="$image"/></View>"#,
                "no <Choices>",
            ),
            (
                r#"<View><Text name="t" value="$t"/><Choices name="c" toName="t"/></View>"#,
                "no <Image>",
            ),
            (
                r#"<View><Image name="i" value="$image"/><Choices name="c" toName="t"/></View>"#,
                "toName=\"t\"",
            ),
            (
                r#"<View><Image name="i" value="image"/><Choices name="c" toName="i"/></View>"#,
                "value=\"image\"",
            ),
            ("<View><Image", "not valid XML"),
        ] {
            let e = Interface::parse(xml).unwrap_err().to_string();
            assert!(e.contains(says), "{xml}: {e}");
        }
    }
}

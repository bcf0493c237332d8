//! What is checked in an ONNX graph before it is built: operators the engine implements, and
//! the one image input.

use std::collections::BTreeSet;

use tract_onnx::pb::{
    self, tensor_shape_proto::dimension::Value as Dim, type_proto::Value as Type,
};

/// An operator the engine lacks, and the first node that uses it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Unsupported {
    /// The operator (`op_type`, with its domain when not the default one).
    pub operator: String,
    /// The first node using it (its name, or its first output when it has none).
    pub node: String,
    /// How many nodes use it.
    pub nodes: usize,
}

impl std::fmt::Display for Unsupported {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "operator `{}` (node `{}`", self.operator, self.node)?;
        if self.nodes > 1 {
            write!(f, " and {} more", self.nodes - 1)?;
        }
        write!(f, ") is")
    }
}

/// Every operator of `graph` (and of the graphs inside its nodes' attributes) that `onnx`
/// has no builder for, in the order first met.
pub fn unsupported_operators(onnx: &tract_onnx::Onnx, graph: &pb::GraphProto) -> Vec<Unsupported> {
    let mut out: Vec<Unsupported> = Vec::new();
    let mut stack = vec![graph];
    while let Some(g) = stack.pop() {
        for node in &g.node {
            for a in &node.attribute {
                stack.extend(a.g.iter());
                stack.extend(a.graphs.iter());
            }
            if onnx.op_register.0.contains_key(&node.op_type) {
                continue;
            }
            let operator = match node.domain.as_str() {
                "" | "ai.onnx" => node.op_type.clone(),
                d => format!("{d}.{}", node.op_type),
            };
            match out.iter_mut().find(|u| u.operator == operator) {
                Some(u) => u.nodes += 1,
                None => out.push(Unsupported {
                    operator,
                    node: if node.name.is_empty() {
                        node.output.first().cloned().unwrap_or_default()
                    } else {
                        node.name.clone()
                    },
                    nodes: 1,
                }),
            }
        }
    }
    out
}

/// The graph's one input that is not an initializer: its name and its dimensions as written
/// (a number, a symbol's name, or `?`).
pub fn image_input(graph: &pb::GraphProto) -> Result<(String, Vec<String>), String> {
    let inits: BTreeSet<&str> = graph.initializer.iter().map(|t| t.name.as_str()).collect();
    let inputs: Vec<&pb::ValueInfoProto> = graph
        .input
        .iter()
        .filter(|i| !inits.contains(i.name.as_str()))
        .collect();
    let [input] = inputs.as_slice() else {
        return Err(format!(
            "the model has {} inputs ({}); Curio feeds one, the images",
            inputs.len(),
            inputs
                .iter()
                .map(|i| format!("`{}`", i.name))
                .collect::<Vec<_>>()
                .join(", ")
        ));
    };
    let Some(Type::TensorType(t)) = input.r#type.as_ref().and_then(|t| t.value.as_ref()) else {
        return Err(format!("input `{}` is not a tensor", input.name));
    };
    if t.elem_type != pb::tensor_proto::DataType::Float as i32 {
        return Err(format!(
            "input `{}` is of element type {} in the file; Curio feeds float32 images",
            input.name,
            pb::tensor_proto::DataType::try_from(t.elem_type)
                .map(|d| d.as_str_name().to_string())
                .unwrap_or_else(|_| t.elem_type.to_string())
        ));
    }
    let dims = t
        .shape
        .as_ref()
        .map(|s| {
            s.dim
                .iter()
                .map(|d| match &d.value {
                    Some(Dim::DimValue(v)) => v.to_string(),
                    Some(Dim::DimParam(p)) if !p.is_empty() => p.clone(),
                    _ => "?".into(),
                })
                .collect()
        })
        .unwrap_or_default();
    Ok((input.name.clone(), dims))
}

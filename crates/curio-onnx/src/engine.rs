//! ONNX graphs of the MobileNet shape run on Curio's channels-last engine
//! (`curio_backbone::nhwc`) instead of tract: a stem convolution, inverted residual blocks
//! (an optional 1x1 expansion, a depthwise convolution, a linear 1x1 projection, an optional
//! residual add), a 1x1 head and a global average pool. Each convolution may be followed by a
//! `BatchNormalization` (folded in here) and by `Relu` or `Clip(0, 6)`. Any other graph is
//! left to tract; nothing is guessed: a graph either matches node for node or is not taken.

use std::collections::HashMap;

use candle_core::{Device, Tensor};
use curio_backbone::layers::{Act, ConvBn, ConvSpec, Padding};
use curio_backbone::nhwc::{BlockConvs, Engine};
use tract_onnx::pb;

/// The graph's float initializers, by name.
struct Weights<'g>(HashMap<&'g str, &'g pb::TensorProto>);

impl Weights<'_> {
    /// An initializer's values and dims, when it is plain float32 data in the file.
    fn get(&self, name: &str) -> Option<(Vec<f32>, Vec<usize>)> {
        let t = self.0.get(name)?;
        if t.data_type != pb::tensor_proto::DataType::Float as i32 || !t.external_data.is_empty() {
            return None;
        }
        let dims: Vec<usize> = t
            .dims
            .iter()
            .map(|&d| usize::try_from(d).ok())
            .collect::<Option<_>>()?;
        let n: usize = dims.iter().product();
        let v: Vec<f32> = if !t.raw_data.is_empty() {
            t.raw_data
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
                .collect()
        } else {
            t.float_data.clone()
        };
        (v.len() == n).then_some((v, dims))
    }

    /// A scalar initializer.
    fn scalar(&self, name: &str) -> Option<f32> {
        let (v, _) = self.get(name)?;
        (v.len() == 1).then(|| v[0])
    }
}

fn ints<'a>(n: &'a pb::NodeProto, name: &str) -> Option<&'a [i64]> {
    n.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| a.ints.as_slice())
}
fn int(n: &pb::NodeProto, name: &str) -> Option<i64> {
    n.attribute.iter().find(|a| a.name == name).map(|a| a.i)
}
fn float(n: &pb::NodeProto, name: &str) -> Option<f32> {
    n.attribute.iter().find(|a| a.name == name).map(|a| a.f)
}
fn text(n: &pb::NodeProto, name: &str) -> Option<String> {
    n.attribute
        .iter()
        .find(|a| a.name == name)
        .map(|a| String::from_utf8_lossy(&a.s).into_owned())
}

struct Graph<'g> {
    w: Weights<'g>,
    /// The nodes reading each value.
    readers: HashMap<&'g str, Vec<&'g pb::NodeProto>>,
}

/// One convolution with what follows it: its layer and the value it ends in.
struct Layer {
    conv: ConvBn,
    out: String,
    dense_1x1: bool,
    depthwise: bool,
}

impl<'g> Graph<'g> {
    fn readers(&self, v: &str) -> &[&'g pb::NodeProto] {
        self.readers.get(v).map_or(&[], |r| r.as_slice())
    }

    /// The only reader of `v`.
    fn sole(&self, v: &str) -> Option<&'g pb::NodeProto> {
        match self.readers(v) {
            [n] => Some(n),
            _ => None,
        }
    }

    /// The convolution reading `x` (the only `Conv` among its readers), its batch norm and
    /// activation.
    fn layer(&self, x: &str) -> Option<Layer> {
        let convs: Vec<_> = self
            .readers(x)
            .iter()
            .filter(|n| n.op_type == "Conv")
            .collect();
        let [conv] = convs.as_slice() else {
            return None;
        };
        if conv.input.first().map(String::as_str) != Some(x) || conv.output.len() != 1 {
            return None;
        }
        let (wv, wd) = self.w.get(conv.input.get(1)?)?;
        let [cout, cin_g, k, k2] = wd[..] else {
            return None;
        };
        if k != k2 {
            return None;
        }
        let group = int(conv, "group").unwrap_or(1) as usize;
        let stride = match ints(conv, "strides") {
            None => 1,
            Some([a, b]) if a == b => *a as usize,
            _ => return None,
        };
        if ints(conv, "dilations").is_some_and(|d| d.iter().any(|&v| v != 1)) {
            return None;
        }
        let auto = text(conv, "auto_pad").unwrap_or_else(|| "NOTSET".into());
        let pads = ints(conv, "pads").unwrap_or(&[]);
        let padding = match auto.as_str() {
            "SAME_UPPER" => Padding::TfSame,
            "NOTSET"
                if pads.iter().all(|&p| p as usize == k / 2) && (pads.len() == 4 || k == 1) =>
            {
                Padding::Symmetric
            }
            "VALID" if k == 1 => Padding::Symmetric,
            _ => return None,
        };
        let depthwise = group > 1;
        let cin = if depthwise {
            if group != cout || cin_g != 1 {
                return None;
            }
            cout
        } else {
            if group != 1 {
                return None;
            }
            cin_g
        };
        let mut bias = match conv.input.get(2) {
            Some(b) if !b.is_empty() => self.w.get(b)?.0,
            _ => vec![0.0; cout],
        };
        if bias.len() != cout {
            return None;
        }
        let mut weight = wv;
        let mut out = conv.output[0].clone();
        let mut next = self.sole(&out);
        if let Some(bn) = next.filter(|n| n.op_type == "BatchNormalization") {
            let get = |i: usize| {
                self.w
                    .get(bn.input.get(i)?)
                    .map(|v| v.0)
                    .filter(|v| v.len() == cout)
            };
            let (g, b, m, v) = (get(1)?, get(2)?, get(3)?, get(4)?);
            let eps = float(bn, "epsilon").unwrap_or(1e-5);
            let per = weight.len() / cout;
            for c in 0..cout {
                let scale = g[c] / (v[c] + eps).sqrt();
                weight[c * per..(c + 1) * per]
                    .iter_mut()
                    .for_each(|x| *x *= scale);
                bias[c] = b[c] + (bias[c] - m[c]) * scale;
            }
            out = bn.output.first()?.clone();
            next = self.sole(&out);
        }
        let mut act = Act::None;
        if let Some(a) = next {
            let relu6 = a.op_type == "Clip" && {
                let lo = a
                    .input
                    .get(1)
                    .filter(|s| !s.is_empty())
                    .and_then(|n| self.w.scalar(n))
                    .or_else(|| float(a, "min"));
                let hi = a
                    .input
                    .get(2)
                    .filter(|s| !s.is_empty())
                    .and_then(|n| self.w.scalar(n))
                    .or_else(|| float(a, "max"));
                lo == Some(0.0) && hi == Some(6.0)
            };
            if relu6 || a.op_type == "Relu" {
                act = if relu6 { Act::Relu6 } else { Act::Relu };
                out = a.output.first()?.clone();
            }
        }
        let weight = Tensor::from_vec(weight, (cout, cin_g, k, k), &Device::Cpu).ok()?;
        let spec = ConvSpec {
            cin,
            cout,
            k,
            stride,
            depthwise,
            padding,
            act,
            eps: 0.0,
        };
        Some(Layer {
            conv: ConvBn::folded(weight, bias, spec).ok()?,
            out,
            dense_1x1: !depthwise && k == 1,
            depthwise,
        })
    }
}

/// The engine for `graph` when it has the MobileNet shape end to end and its output `output`
/// is the pooled (batch, channels) features (`pooled`: a Flatten of the global average pool)
/// or the head's map (`!pooled`, for `pool = "mean"`).
pub(crate) fn mobile_engine(
    graph: &pb::GraphProto,
    input: &str,
    output: &str,
    pooled: bool,
) -> Option<Engine> {
    let mut readers: HashMap<&str, Vec<&pb::NodeProto>> = HashMap::new();
    for n in &graph.node {
        for i in &n.input {
            readers.entry(i.as_str()).or_default().push(n);
        }
    }
    let g = Graph {
        w: Weights(
            graph
                .initializer
                .iter()
                .map(|t| (t.name.as_str(), t))
                .collect(),
        ),
        readers,
    };
    let stem = g.layer(input)?;
    if stem.depthwise || stem.conv.weight().dims()[1] != 3 {
        return None;
    }
    let mut x = stem.out.clone();
    let mut blocks: Vec<(Option<Layer>, Layer, Layer, bool)> = Vec::new();
    let head = loop {
        let first = g.layer(&x)?;
        let pools = |v: &str| {
            g.readers(v)
                .iter()
                .any(|n| n.op_type == "GlobalAveragePool")
        };
        if first.dense_1x1 && (pools(&first.out) || (!pooled && first.out == output)) {
            break first;
        }
        let (expand, dw) = if first.depthwise {
            (None, first)
        } else if first.dense_1x1 {
            let dw = g.layer(&first.out)?;
            (Some(first), dw)
        } else {
            return None;
        };
        if !dw.depthwise {
            return None;
        }
        let project = g.layer(&dw.out)?;
        if !project.dense_1x1 || project.conv.act() != Act::None {
            return None;
        }
        // The residual add reads this block's input and output, and nothing else reads either
        // of them; without one, the output goes on to the next block (whose own residual add
        // may read it).
        let adds: Vec<_> = g
            .readers(&project.out)
            .iter()
            .filter(|n| n.op_type == "Add" && n.input.len() == 2 && n.input.contains(&x))
            .collect();
        let residual = match adds.as_slice() {
            [add] if g.readers(&project.out).len() == 1 && g.readers(&x).len() == 2 => {
                x = add.output.first()?.clone();
                true
            }
            [] if g.readers(&x).len() == 1 => {
                x = project.out.clone();
                false
            }
            _ => return None,
        };
        blocks.push((expand, dw, project, residual));
    };
    if pooled {
        let gap = g
            .sole(&head.out)
            .filter(|n| n.op_type == "GlobalAveragePool")?;
        let flat = g
            .sole(gap.output.first()?)
            .filter(|n| n.op_type == "Flatten" && int(n, "axis").unwrap_or(1) == 1)?;
        if flat.output.first()? != output {
            return None;
        }
    } else if head.out != output {
        return None;
    }
    let convs = blocks.iter().map(|(e, d, p, r)| BlockConvs {
        expand: e.as_ref().map(|l| &l.conv),
        depthwise: &d.conv,
        project: &p.conv,
        residual: *r,
    });
    Engine::new(&stem.conv, convs, &head.conv).ok()
}

//! The part of an ONNX file the native UNet reads: the graph's nodes (op
//! type, inputs, outputs, attributes) and its float32 initializers.
//!
//! Message and field numbers are those of `onnx/onnx.proto` (ModelProto 7
//! `graph`; GraphProto 1 `node`, 5 `initializer`; NodeProto 1 `input`, 2
//! `output`, 3 `name`, 4 `op_type`, 5 `attribute`; AttributeProto 1 `name`,
//! 2 `f`, 3 `i`, 5 `t`, 8 `ints`; TensorProto 1 `dims`, 2 `data_type`, 4
//! `float_data`, 7 `int64_data`, 8 `name`, 9 `raw_data`, 14
//! `data_location`). Every other field is skipped by the decoder.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use prost::Message;

use super::PolicyError;

/// `TensorProto.DataType.FLOAT`.
const FLOAT: i32 = 1;
/// `TensorProto.DataType.INT64`.
const INT64: i32 = 7;
/// `TensorProto.DataLocation.EXTERNAL`.
const EXTERNAL: i32 = 1;

#[derive(Clone, PartialEq, Message)]
struct ModelProto {
    #[prost(message, optional, tag = "7")]
    graph: Option<GraphProto>,
}

#[derive(Clone, PartialEq, Message)]
struct GraphProto {
    #[prost(message, repeated, tag = "1")]
    node: Vec<NodeProto>,
    #[prost(message, repeated, tag = "5")]
    initializer: Vec<TensorProto>,
}

/// One node of the graph.
#[derive(Clone, PartialEq, Message)]
pub(crate) struct NodeProto {
    /// Input tensor names.
    #[prost(string, repeated, tag = "1")]
    pub input: Vec<String>,
    /// Output tensor names.
    #[prost(string, repeated, tag = "2")]
    pub output: Vec<String>,
    /// The node's name.
    #[prost(string, tag = "3")]
    pub name: String,
    /// The operator (`Conv`, `Gemm`, ...).
    #[prost(string, tag = "4")]
    pub op_type: String,
    #[prost(message, repeated, tag = "5")]
    attribute: Vec<AttributeProto>,
}

#[derive(Clone, PartialEq, Message)]
struct AttributeProto {
    #[prost(string, tag = "1")]
    name: String,
    #[prost(float, tag = "2")]
    f: f32,
    #[prost(int64, tag = "3")]
    i: i64,
    #[prost(message, optional, tag = "5")]
    t: Option<TensorProto>,
    #[prost(int64, repeated, tag = "8")]
    ints: Vec<i64>,
}

#[derive(Clone, PartialEq, Message)]
struct TensorProto {
    #[prost(int64, repeated, tag = "1")]
    dims: Vec<i64>,
    #[prost(int32, tag = "2")]
    data_type: i32,
    #[prost(float, repeated, tag = "4")]
    float_data: Vec<f32>,
    #[prost(int64, repeated, tag = "7")]
    int64_data: Vec<i64>,
    #[prost(string, tag = "8")]
    name: String,
    #[prost(bytes = "vec", tag = "9")]
    raw_data: Vec<u8>,
    #[prost(int32, tag = "14")]
    data_location: i32,
}

/// A constant tensor of the graph (an initializer or a `Constant` node's
/// value), float32 or int64, row-major.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Constant {
    /// float32 values and the shape.
    F32(Vec<f32>, Vec<usize>),
    /// int64 values and the shape.
    I64(Vec<i64>, Vec<usize>),
}

/// A decoded graph: its nodes in file order, its constants by tensor name
/// (initializers, `Constant` nodes and `Identity` aliases of either).
pub(crate) struct Graph {
    path: PathBuf,
    /// Nodes in file order (a topological order, as ONNX requires).
    pub nodes: Vec<NodeProto>,
    constants: HashMap<String, Constant>,
    /// Index of the node that produces each tensor.
    producer: HashMap<String, usize>,
    /// Indices of the nodes that read each tensor.
    consumers: HashMap<String, Vec<usize>>,
}

impl Graph {
    /// Reads and decodes `path`.
    pub fn load(path: &Path) -> Result<Self, PolicyError> {
        let bytes =
            crate::fsutil::read_regular(path, crate::fsutil::MAX_MODEL_BYTES).map_err(|e| {
                PolicyError::Io {
                    path: path.to_path_buf(),
                    why: e.to_string(),
                }
            })?;
        Self::decode(path, &bytes)
    }

    /// Decodes the bytes of an ONNX file (`path` names it in errors).
    pub fn decode(path: &Path, bytes: &[u8]) -> Result<Self, PolicyError> {
        let err = |why: String| PolicyError::Graph {
            path: path.to_path_buf(),
            why,
        };
        let model = ModelProto::decode(bytes)
            .map_err(|e| err(format!("not an ONNX model (protobuf: {e})")))?;
        let graph = model
            .graph
            .ok_or_else(|| err("not an ONNX model (no graph)".into()))?;
        let mut constants = HashMap::new();
        for t in graph.initializer {
            let name = t.name.clone();
            let c = constant(t).map_err(|why| err(format!("initializer {name:?}: {why}")))?;
            constants.insert(name, c);
        }
        let mut producer = HashMap::new();
        let mut consumers: HashMap<String, Vec<usize>> = HashMap::new();
        for (k, n) in graph.node.iter().enumerate() {
            for o in &n.output {
                producer.insert(o.clone(), k);
            }
            for i in &n.input {
                consumers.entry(i.clone()).or_default().push(k);
            }
            if n.op_type == "Constant" {
                let t = n
                    .attribute
                    .iter()
                    .find(|a| a.name == "value")
                    .and_then(|a| a.t.clone());
                // a Constant that holds something else (a string, a sparse
                // tensor) is not one the UNet reads: leave it out
                if let (Some(t), Some(out)) = (t, n.output.first())
                    && let Ok(c) = constant(t)
                {
                    constants.insert(out.clone(), c);
                }
            }
        }
        // Identity of a constant is the constant (the exporter deduplicates
        // equal initializers behind Identity nodes)
        for n in &graph.node {
            if n.op_type == "Identity"
                && let (Some(i), Some(o)) = (n.input.first(), n.output.first())
                && let Some(c) = constants.get(i).cloned()
            {
                constants.insert(o.clone(), c);
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            nodes: graph.node,
            constants,
            producer,
            consumers,
        })
    }

    /// An error about this graph.
    pub fn error(&self, why: impl Into<String>) -> PolicyError {
        PolicyError::Graph {
            path: self.path.clone(),
            why: why.into(),
        }
    }

    /// The constant named `name`, if the graph holds one.
    pub fn constant(&self, name: &str) -> Option<&Constant> {
        self.constants.get(name)
    }

    /// The float32 constant `name` with its shape, or an error naming it.
    pub fn f32_constant(&self, name: &str) -> Result<(&[f32], &[usize]), PolicyError> {
        match self.constants.get(name) {
            Some(Constant::F32(v, s)) => Ok((v, s)),
            Some(Constant::I64(..)) => Err(self.error(format!("{name:?} is int64, not float32"))),
            None => Err(self.error(format!("no constant {name:?}"))),
        }
    }

    /// The node that produces tensor `name`.
    pub fn producer(&self, name: &str) -> Option<&NodeProto> {
        self.producer.get(name).map(|&k| &self.nodes[k])
    }

    /// The nodes that read tensor `name`.
    pub fn consumers(&self, name: &str) -> impl Iterator<Item = &NodeProto> {
        self.consumers
            .get(name)
            .into_iter()
            .flatten()
            .map(|&k| &self.nodes[k])
    }
}

impl NodeProto {
    /// Integer attribute `name`.
    pub fn attr_i(&self, name: &str) -> Option<i64> {
        self.attribute.iter().find(|a| a.name == name).map(|a| a.i)
    }

    /// Float attribute `name`.
    pub fn attr_f(&self, name: &str) -> Option<f32> {
        self.attribute.iter().find(|a| a.name == name).map(|a| a.f)
    }

    /// Integer-list attribute `name`.
    pub fn attr_ints(&self, name: &str) -> Option<&[i64]> {
        self.attribute
            .iter()
            .find(|a| a.name == name)
            .map(|a| a.ints.as_slice())
    }
}

/// A tensor's values, float32 or int64, from `raw_data` (little-endian) or
/// the typed field.
fn constant(t: TensorProto) -> Result<Constant, String> {
    if t.data_location == EXTERNAL {
        return Err(
            "stored in an external file (not supported: export without external data)".into(),
        );
    }
    let shape: Vec<usize> = t
        .dims
        .iter()
        .map(|&d| usize::try_from(d).map_err(|_| format!("dimension {d}")))
        .collect::<Result<_, _>>()?;
    let n = shape
        .iter()
        .try_fold(1usize, |a, &d| a.checked_mul(d))
        .ok_or("too many values")?;
    let raw = |width: usize| -> Result<Option<&[u8]>, String> {
        if t.raw_data.is_empty() {
            return Ok(None);
        }
        if t.raw_data.len() != n * width {
            return Err(format!(
                "{} bytes of data for shape {shape:?} ({} expected)",
                t.raw_data.len(),
                n * width
            ));
        }
        Ok(Some(&t.raw_data))
    };
    match t.data_type {
        FLOAT => {
            let v: Vec<f32> = match raw(4)? {
                Some(b) => b
                    .chunks_exact(4)
                    .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .collect(),
                None => t.float_data.clone(),
            };
            if v.len() != n {
                return Err(format!("{} values for shape {shape:?}", v.len()));
            }
            Ok(Constant::F32(v, shape))
        }
        INT64 => {
            let v: Vec<i64> = match raw(8)? {
                Some(b) => b
                    .chunks_exact(8)
                    .map(|c| i64::from_le_bytes([c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]))
                    .collect(),
                None => t.int64_data.clone(),
            };
            if v.len() != n {
                return Err(format!("{} values for shape {shape:?}", v.len()));
            }
            Ok(Constant::I64(v, shape))
        }
        other => Err(format!("data type {other} (float32 or int64 expected)")),
    }
}

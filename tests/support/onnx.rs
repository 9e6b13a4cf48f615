//! Tiny ONNX models written as protobuf bytes by hand, so the depth tests
//! need no Python: `image [1,3,H,W] -> depth`, and models of wrong shapes.
//!
//! Only the few fields of `onnx.proto` these graphs use are encoded
//! (field numbers from onnx.proto3): ModelProto, GraphProto, NodeProto,
//! AttributeProto, ValueInfoProto, TypeProto and TensorShapeProto.

/// The ONNX Runtime library the tests load: `ORT_DYLIB_PATH`. Unset, the
/// ONNX tests skip with a message, unless `SEESAY_REQUIRE_ORT=1` (CI) makes
/// that a failure.
pub fn runtime_library() -> Option<std::path::PathBuf> {
    match std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        Some(p) => Some(std::path::PathBuf::from(p)),
        None => {
            let required = std::env::var("SEESAY_REQUIRE_ORT").is_ok_and(|v| v == "1");
            assert!(
                !required,
                "SEESAY_REQUIRE_ORT=1 but ORT_DYLIB_PATH is not set: run tests/fetch-onnxruntime"
            );
            eprintln!("SKIPPED: ORT_DYLIB_PATH is not set; run tests/fetch-onnxruntime and export the path it prints");
            None
        }
    }
}

/// ONNX `TensorProto.DataType` FLOAT.
pub const FLOAT: i64 = 1;
/// ONNX `TensorProto.DataType` INT64.
pub const INT64: i64 = 7;

/// A protobuf message being written.
#[derive(Default, Clone)]
pub struct Message(Vec<u8>);

impl Message {
    fn varint(&mut self, mut value: u64) {
        loop {
            let byte = (value & 0x7f) as u8;
            value >>= 7;
            if value == 0 {
                self.0.push(byte);
                return;
            }
            self.0.push(byte | 0x80);
        }
    }

    fn key(&mut self, field: u32, wire_type: u8) {
        self.varint(((field as u64) << 3) | wire_type as u64);
    }

    /// An int32/int64/enum field (negative values as ten-byte two's complement).
    pub fn int(mut self, field: u32, value: i64) -> Self {
        self.key(field, 0);
        self.varint(value as u64);
        self
    }

    /// A string or bytes field.
    pub fn bytes(mut self, field: u32, value: &[u8]) -> Self {
        self.key(field, 2);
        self.varint(value.len() as u64);
        self.0.extend_from_slice(value);
        self
    }

    pub fn string(self, field: u32, value: &str) -> Self {
        self.bytes(field, value.as_bytes())
    }

    /// An embedded message field.
    pub fn message(self, field: u32, value: Message) -> Self {
        self.bytes(field, &value.0)
    }

    pub fn into_bytes(self) -> Vec<u8> {
        self.0
    }
}

/// A tensor dimension: a fixed size or a named (dynamic) one.
#[derive(Clone, Copy)]
pub enum Dim {
    Fixed(i64),
    Named(&'static str),
}

/// `ValueInfoProto` of a tensor.
pub fn tensor_info(name: &str, elem_type: i64, dims: &[Dim]) -> Message {
    let shape = dims.iter().fold(Message::default(), |shape, dim| {
        let d = match *dim {
            Dim::Fixed(v) => Message::default().int(1, v),
            Dim::Named(p) => Message::default().string(2, p),
        };
        shape.message(1, d)
    });
    let tensor = Message::default().int(1, elem_type).message(2, shape);
    let type_proto = Message::default().message(1, tensor);
    Message::default().string(1, name).message(2, type_proto)
}

/// `AttributeProto` of type INTS.
pub fn attr_ints(name: &str, values: &[i64]) -> Message {
    let attr = values
        .iter()
        .fold(Message::default().string(1, name), |m, &v| m.int(8, v));
    attr.int(20, 7)
}

/// `AttributeProto` of type INT.
pub fn attr_int(name: &str, value: i64) -> Message {
    Message::default().string(1, name).int(3, value).int(20, 2)
}

/// `NodeProto`.
pub fn node(op_type: &str, inputs: &[&str], outputs: &[&str], attributes: Vec<Message>) -> Message {
    let mut n = Message::default();
    for i in inputs {
        n = n.string(1, i);
    }
    for o in outputs {
        n = n.string(2, o);
    }
    n = n.string(3, &format!("{op_type}_0")).string(4, op_type);
    for a in attributes {
        n = n.message(5, a);
    }
    n
}

/// `ModelProto` bytes: IR version 9 (ONNX Runtime 1.31 reads up to 13), opset 13.
pub fn model(nodes: Vec<Message>, inputs: Vec<Message>, outputs: Vec<Message>) -> Vec<u8> {
    let mut graph = Message::default();
    for n in nodes {
        graph = graph.message(1, n);
    }
    graph = graph.string(2, "seesay_test_graph");
    for i in inputs {
        graph = graph.message(11, i);
    }
    for o in outputs {
        graph = graph.message(12, o);
    }
    let opset = Message::default().string(1, "").int(2, 13);
    Message::default()
        .int(1, 9)
        .string(2, "seesay-tests")
        .message(7, graph)
        .message(8, opset)
        .into_bytes()
}

use Dim::{Fixed, Named};

/// Depth = mean of the three normalised channels: `image [1,3,H,W] -> depth [1,H,W]`, H and W dynamic.
pub fn mean_depth_model() -> Vec<u8> {
    model(
        vec![node(
            "ReduceMean",
            &["image"],
            &["depth"],
            vec![attr_ints("axes", &[1]), attr_int("keepdims", 0)],
        )],
        vec![tensor_info(
            "image",
            FLOAT,
            &[Fixed(1), Fixed(3), Named("height"), Named("width")],
        )],
        vec![tensor_info(
            "depth",
            FLOAT,
            &[Fixed(1), Named("height"), Named("width")],
        )],
    )
}

/// The same with fixed spatial dims and a `[1,1,H,W]` output.
pub fn fixed_mean_depth_model(height: i64, width: i64) -> Vec<u8> {
    model(
        vec![node(
            "ReduceMean",
            &["pixel_values"],
            &["predicted_depth"],
            vec![attr_ints("axes", &[1]), attr_int("keepdims", 1)],
        )],
        vec![tensor_info(
            "pixel_values",
            FLOAT,
            &[Fixed(1), Fixed(3), Fixed(height), Fixed(width)],
        )],
        vec![tensor_info(
            "predicted_depth",
            FLOAT,
            &[Fixed(1), Fixed(1), Fixed(height), Fixed(width)],
        )],
    )
}

/// Wrong output: the image passed through, `[1,3,H,W]`.
pub fn three_channel_output_model() -> Vec<u8> {
    model(
        vec![node("Identity", &["image"], &["depth"], vec![])],
        vec![tensor_info(
            "image",
            FLOAT,
            &[Fixed(1), Fixed(3), Named("height"), Named("width")],
        )],
        vec![tensor_info(
            "depth",
            FLOAT,
            &[Fixed(1), Fixed(3), Named("height"), Named("width")],
        )],
    )
}

/// Wrong input: rank 3, `[3,H,W]`.
pub fn rank3_input_model() -> Vec<u8> {
    model(
        vec![node(
            "ReduceMean",
            &["image"],
            &["depth"],
            vec![attr_ints("axes", &[0]), attr_int("keepdims", 1)],
        )],
        vec![tensor_info(
            "image",
            FLOAT,
            &[Fixed(3), Named("height"), Named("width")],
        )],
        vec![tensor_info(
            "depth",
            FLOAT,
            &[Fixed(1), Named("height"), Named("width")],
        )],
    )
}

/// A raw-YOLOX-shaped model whose output does not depend on its image: input
/// `images [1,3,height,width]`, output `output [1,rows,columns]` = `values` (a
/// `Constant` node), for decoding through real inference at sizes and class counts
/// the shipped model does not have.
pub fn constant_yolox_model(height: i64, width: i64, rows: i64, columns: i64, values: &[f32]) -> Vec<u8> {
    assert_eq!(values.len() as i64, rows * columns);
    let raw: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
    let tensor = [1, rows, columns]
        .iter()
        .fold(Message::default(), |t, &d| t.int(1, d))
        .int(2, FLOAT)
        .bytes(9, &raw);
    // AttributeProto of type TENSOR (4): the tensor is field 5.
    let value = Message::default().string(1, "value").message(5, tensor).int(20, 4);
    model(
        vec![node("Constant", &[], &["output"], vec![value])],
        vec![tensor_info(
            "images",
            FLOAT,
            &[Fixed(1), Fixed(3), Fixed(height), Fixed(width)],
        )],
        vec![tensor_info("output", FLOAT, &[Fixed(1), Fixed(rows), Fixed(columns)])],
    )
}

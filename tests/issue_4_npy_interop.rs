//! Issue 4: our pickle/npy codec and NumPy read each other's files. Skipped, with a printed
//! reason, only when no python3 with numpy exists (tools/setup.sh installs python3-numpy);
//! under CI=true that is a failure.

use crate::common;

use common::{numpy_python, temp_dir};

use std::process::Command;

use alignsim::formats::npy::{self, Array, ArrayData, Value};

fn python(interpreter: &str, script: &str) -> String {
    let output = Command::new(interpreter)
        .args(["-c", script])
        .output()
        .unwrap();
    assert!(
        output.status.success(),
        "python failed:\n{}\n{}",
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    String::from_utf8_lossy(&output.stdout).to_string()
}

#[test]
fn numpy_loads_what_we_write() {
    let Some(py) = numpy_python() else { return };
    let dir = temp_dir("npy-write");
    std::fs::create_dir_all(&dir).unwrap();
    let value = Value::dict([
        (
            "color",
            Value::List(vec![
                Value::Int(1_700_000_000_000),
                Value::Int(1_700_000_000_100),
            ]),
        ),
        (
            "intrinsics",
            Value::Array(Array::f64(vec![3, 4], (0..12).map(f64::from).collect())),
        ),
        (
            "extrinsics",
            Value::Array(Array::f64(
                vec![1, 4, 4],
                (0..16).map(|i| f64::from(i) * 0.5).collect(),
            )),
        ),
        (
            "depth",
            Value::Array(Array {
                shape: vec![2, 3],
                data: ArrayData::U16(vec![0, 1, 2, 1000, 65535, 7]),
            }),
        ),
        ("name", Value::str("cam_104122061850")),
        (
            "flags",
            Value::Tuple(vec![Value::Bool(true), Value::None, Value::Float(0.25)]),
        ),
        (
            "by_time",
            Value::Dict(vec![(
                Value::Int(1_700_000_000_000),
                Value::dict([("w", Value::Float(85.0))]),
            )]),
        ),
        ("negative", Value::Int(-123_456_789_012)),
    ]);
    let path = dir.join("ours.npy");
    std::fs::write(&path, npy::write_object(&value)).unwrap();
    let out = python(
        &py,
        &format!(
            r#"
import numpy as np
d = np.load({path:?}, allow_pickle=True).item()
assert isinstance(d, dict), type(d)
assert d["color"] == [1700000000000, 1700000000100]
k = d["intrinsics"]; assert isinstance(k, np.ndarray) and k.dtype == np.float64 and k.shape == (3, 4), (k.dtype, k.shape)
assert (k.ravel() == np.arange(12)).all()
e = d["extrinsics"]; assert e.shape == (1, 4, 4) and e[0, 1, 2] == 3.0
z = d["depth"]; assert z.dtype == np.uint16 and z[1, 1] == 65535
assert d["name"] == "cam_104122061850"
assert d["flags"] == (True, None, 0.25)
assert d["by_time"][1700000000000]["w"] == 85.0
assert d["negative"] == -123456789012
print("ok")
"#,
            path = path.display().to_string()
        ),
    );
    assert_eq!(out.trim(), "ok");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn we_read_what_numpy_writes_with_every_protocol() {
    let Some(py) = numpy_python() else { return };
    let dir = temp_dir("npy-read");
    std::fs::create_dir_all(&dir).unwrap();
    python(
        &py,
        &format!(
            r#"
import numpy as np
d = {{
    "color": [1629448209593, 1629448209737],
    "tcp": np.array([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]),
    "joint": np.arange(6, dtype=np.float32).reshape(2, 3),
    "ids": np.array([1, 2, 3], dtype=np.int64),
    "mask": np.array([True, False]),
    "scalar_f": np.float64(2.5),
    "scalar_i": np.int64(-7),
    "nan": float("nan"),
    "nested": {{1629448209593: {{"gripper_info": np.array([85.0, 0.0, 0.0])}}}},
    "text": "reaching ",
    "none": None,
    "tuple": (1, "a"),
    "big": 2**62,
}}
import pickle
arr = np.array(d, dtype=object)
for protocol in (2, 3, 4, 5):
    with open({dir:?} + "/p%d.npy" % protocol, "wb") as f:
        # np.save always pickles with protocol 3; write its header, then the chosen protocol.
        np.lib.format.write_array_header_1_0(f, np.lib.format.header_data_from_array_1_0(arr))
        pickle.dump(arr, f, protocol=protocol)
np.save({dir:?} + "/plain.npy", np.arange(10, dtype=np.float64).reshape(2, 5))
"#,
            dir = dir.display().to_string()
        ),
    );
    for protocol in 2..=5 {
        let bytes = std::fs::read(dir.join(format!("p{protocol}.npy"))).unwrap();
        let value = npy::read(&bytes).unwrap_or_else(|e| panic!("protocol {protocol}: {e}"));
        let get = |key: &str| {
            value
                .get(key)
                .unwrap_or_else(|| panic!("protocol {protocol}: no {key}"))
        };
        assert_eq!(
            get("color"),
            &Value::List(vec![
                Value::Int(1_629_448_209_593),
                Value::Int(1_629_448_209_737)
            ])
        );
        let tcp = get("tcp").as_array().unwrap();
        assert_eq!(tcp.shape, vec![7]);
        assert_eq!(
            tcp.data,
            ArrayData::F64(vec![0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0])
        );
        let joint = get("joint").as_array().unwrap();
        assert_eq!(
            (joint.shape.clone(), joint.data.clone()),
            (
                vec![2, 3],
                ArrayData::F32(vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0])
            )
        );
        assert_eq!(
            get("ids").as_array().unwrap().data,
            ArrayData::I64(vec![1, 2, 3])
        );
        assert_eq!(
            get("mask").as_array().unwrap().data,
            ArrayData::Bool(vec![true, false])
        );
        assert_eq!(get("scalar_f"), &Value::Float(2.5));
        assert_eq!(get("scalar_i"), &Value::Int(-7));
        assert!(get("nan").as_f64().unwrap().is_nan());
        let nested = get("nested");
        let Value::Dict(entries) = nested else {
            panic!("nested is a {}", nested.kind())
        };
        assert_eq!(entries[0].0, Value::Int(1_629_448_209_593));
        assert_eq!(
            entries[0]
                .1
                .get("gripper_info")
                .unwrap()
                .as_array()
                .unwrap()
                .data,
            ArrayData::F64(vec![85.0, 0.0, 0.0])
        );
        assert_eq!(get("text"), &Value::str("reaching "));
        assert_eq!(get("none"), &Value::None);
        assert_eq!(
            get("tuple"),
            &Value::Tuple(vec![Value::Int(1), Value::str("a")])
        );
        assert_eq!(get("big"), &Value::Int(1 << 62));
    }
    let plain = npy::read(&std::fs::read(dir.join("plain.npy")).unwrap()).unwrap();
    let plain = plain.as_array().unwrap();
    assert_eq!(plain.shape, vec![2, 5]);
    assert_eq!(plain.data, ArrayData::F64((0..10).map(f64::from).collect()));
    std::fs::remove_dir_all(&dir).ok();
}

/// Issue 10: every numeric dtype NumPy writes, both byte orders, as plain arrays and inside an
/// object pickle, reads back with the same values (narrow integers widened losslessly).
#[test]
fn every_numeric_dtype_numpy_writes_reads_back() {
    let Some(py) = numpy_python() else { return };
    let dir = temp_dir("npy-dtypes");
    std::fs::create_dir_all(&dir).unwrap();
    let kinds = [
        "i1", "i2", "i4", "i8", "u1", "u2", "u4", "u8", "f2", "f4", "f8", "b1",
    ];
    python(
        &py,
        &format!(
            r#"
import numpy as np
values = [0, 1, 5, 100, 3, 0, 7, 1]
signed = [-3, 0, 5, 100, -128 // 2, 2, 7, -1]
d = {{}}
for kind in {kinds:?}:
    for order in "<>":
        dtype = np.dtype(("?" if kind == "b1" else order + kind))
        v = signed if kind[0] in "if" else values
        a = np.array(v).astype(dtype).reshape(2, 4)
        np.save("{dir}/" + kind + ("le" if order == "<" else "be") + ".npy", a)
        d[kind + order] = a
np.save("{dir}/all.npy", np.array(d, dtype=object))
"#,
            dir = dir.display()
        ),
    );
    let expected = |kind: &str| -> Vec<f64> {
        let v: Vec<f64> = if kind.starts_with('i') || kind.starts_with('f') {
            vec![-3.0, 0.0, 5.0, 100.0, -64.0, 2.0, 7.0, -1.0]
        } else {
            vec![0.0, 1.0, 5.0, 100.0, 3.0, 0.0, 7.0, 1.0]
        };
        if kind == "b1" {
            v.iter().map(|&x| f64::from(u8::from(x != 0.0))).collect()
        } else {
            v
        }
    };
    let numbers = |data: &ArrayData| data.to_f64().expect("a numeric array");
    let all = npy::read(&std::fs::read(dir.join("all.npy")).unwrap()).unwrap();
    for kind in kinds {
        for (order, suffix) in [("<", "le"), (">", "be")] {
            let file = npy::read(&std::fs::read(dir.join(format!("{kind}{suffix}.npy"))).unwrap())
                .unwrap_or_else(|e| panic!("{kind}{suffix}: {e}"));
            let a = file.as_array().unwrap();
            assert_eq!(a.shape, vec![2, 4], "{kind}{suffix}");
            assert_eq!(numbers(&a.data), expected(kind), "{kind}{suffix}");
            let pickled = all
                .get(&format!("{kind}{order}"))
                .unwrap_or_else(|| panic!("{kind}{order} in the pickle"))
                .as_array()
                .unwrap();
            assert_eq!(pickled, a, "{kind}{order}: pickle and plain file agree");
        }
    }
    // A u8 value beyond i64::MAX cannot widen: an error naming it, not a wrapped number.
    python(
        &py,
        &format!(
            "import numpy as np; np.save('{}/huge.npy', np.array([2**63], dtype=np.uint64))",
            dir.display()
        ),
    );
    let error = npy::read(&std::fs::read(dir.join("huge.npy")).unwrap())
        .unwrap_err()
        .to_string();
    assert!(error.contains("exceeds i64::MAX"), "{error}");
    std::fs::remove_dir_all(&dir).ok();
}

//! Typed flat arrays: the `infos/*` columns and the `metadata/*` tree of a D4RL file, kept with
//! their element type so that convert -> export reproduces every value.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};

/// Element type of a typed array. The codes are the on-disk codes of docs/FORMAT.md.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DType {
    F32,
    F64,
    I8,
    I16,
    I32,
    I64,
    U8,
    U16,
    U32,
    U64,
    Bool,
    Str,
}

impl DType {
    const BY_CODE: [DType; 11] = [
        DType::F32,
        DType::F64,
        DType::I8,
        DType::I16,
        DType::I32,
        DType::I64,
        DType::U8,
        DType::U16,
        DType::U32,
        DType::U64,
        DType::Bool,
    ];

    /// The code stored in a trajectory message; strings are never per-step columns.
    pub fn code(self) -> Option<u8> {
        Self::BY_CODE
            .iter()
            .position(|&d| d == self)
            .map(|i| i as u8)
    }

    pub fn from_code(code: u8) -> Option<DType> {
        Self::BY_CODE.get(usize::from(code)).copied()
    }

    /// Bytes per element in a trajectory message.
    pub fn size(self) -> usize {
        match self {
            DType::I8 | DType::U8 | DType::Bool => 1,
            DType::I16 | DType::U16 => 2,
            DType::F32 | DType::I32 | DType::U32 => 4,
            DType::F64 | DType::I64 | DType::U64 | DType::Str => 8,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            DType::F32 => "f32",
            DType::F64 => "f64",
            DType::I8 => "i8",
            DType::I16 => "i16",
            DType::I32 => "i32",
            DType::I64 => "i64",
            DType::U8 => "u8",
            DType::U16 => "u16",
            DType::U32 => "u32",
            DType::U64 => "u64",
            DType::Bool => "bool",
            DType::Str => "str",
        }
    }
}

/// A flat, row-major array of one element type.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Values {
    F32(Vec<f32>),
    F64(Vec<f64>),
    I8(Vec<i8>),
    I16(Vec<i16>),
    I32(Vec<i32>),
    I64(Vec<i64>),
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    U64(Vec<u64>),
    Bool(Vec<bool>),
    Str(Vec<String>),
}

/// Applies `$body` to the inner vector of any `Values` variant.
macro_rules! each_values {
    ($v:expr, $x:ident => $body:expr) => {
        match $v {
            Values::F32($x) => $body,
            Values::F64($x) => $body,
            Values::I8($x) => $body,
            Values::I16($x) => $body,
            Values::I32($x) => $body,
            Values::I64($x) => $body,
            Values::U8($x) => $body,
            Values::U16($x) => $body,
            Values::U32($x) => $body,
            Values::U64($x) => $body,
            Values::Bool($x) => $body,
            Values::Str($x) => $body,
        }
    };
}
pub(crate) use each_values;

impl Values {
    pub fn dtype(&self) -> DType {
        match self {
            Values::F32(_) => DType::F32,
            Values::F64(_) => DType::F64,
            Values::I8(_) => DType::I8,
            Values::I16(_) => DType::I16,
            Values::I32(_) => DType::I32,
            Values::I64(_) => DType::I64,
            Values::U8(_) => DType::U8,
            Values::U16(_) => DType::U16,
            Values::U32(_) => DType::U32,
            Values::U64(_) => DType::U64,
            Values::Bool(_) => DType::Bool,
            Values::Str(_) => DType::Str,
        }
    }

    pub fn len(&self) -> usize {
        each_values!(self, v => v.len())
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// An empty array of the given type with room for `n` elements.
    pub fn with_capacity(dtype: DType, n: usize) -> Values {
        match dtype {
            DType::F32 => Values::F32(Vec::with_capacity(n)),
            DType::F64 => Values::F64(Vec::with_capacity(n)),
            DType::I8 => Values::I8(Vec::with_capacity(n)),
            DType::I16 => Values::I16(Vec::with_capacity(n)),
            DType::I32 => Values::I32(Vec::with_capacity(n)),
            DType::I64 => Values::I64(Vec::with_capacity(n)),
            DType::U8 => Values::U8(Vec::with_capacity(n)),
            DType::U16 => Values::U16(Vec::with_capacity(n)),
            DType::U32 => Values::U32(Vec::with_capacity(n)),
            DType::U64 => Values::U64(Vec::with_capacity(n)),
            DType::Bool => Values::Bool(Vec::with_capacity(n)),
            DType::Str => Values::Str(Vec::with_capacity(n)),
        }
    }

    /// Elements `range` as a new array of the same type.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Values {
        match self {
            Values::F32(v) => Values::F32(v[range].to_vec()),
            Values::F64(v) => Values::F64(v[range].to_vec()),
            Values::I8(v) => Values::I8(v[range].to_vec()),
            Values::I16(v) => Values::I16(v[range].to_vec()),
            Values::I32(v) => Values::I32(v[range].to_vec()),
            Values::I64(v) => Values::I64(v[range].to_vec()),
            Values::U8(v) => Values::U8(v[range].to_vec()),
            Values::U16(v) => Values::U16(v[range].to_vec()),
            Values::U32(v) => Values::U32(v[range].to_vec()),
            Values::U64(v) => Values::U64(v[range].to_vec()),
            Values::Bool(v) => Values::Bool(v[range].to_vec()),
            Values::Str(v) => Values::Str(v[range].to_vec()),
        }
    }

    /// Appends `other`, which must have the same type (checked by the caller's layout).
    pub(crate) fn extend_from(&mut self, other: &Values) -> bool {
        match (self, other) {
            (Values::F32(a), Values::F32(b)) => a.extend_from_slice(b),
            (Values::F64(a), Values::F64(b)) => a.extend_from_slice(b),
            (Values::I8(a), Values::I8(b)) => a.extend_from_slice(b),
            (Values::I16(a), Values::I16(b)) => a.extend_from_slice(b),
            (Values::I32(a), Values::I32(b)) => a.extend_from_slice(b),
            (Values::I64(a), Values::I64(b)) => a.extend_from_slice(b),
            (Values::U8(a), Values::U8(b)) => a.extend_from_slice(b),
            (Values::U16(a), Values::U16(b)) => a.extend_from_slice(b),
            (Values::U32(a), Values::U32(b)) => a.extend_from_slice(b),
            (Values::U64(a), Values::U64(b)) => a.extend_from_slice(b),
            (Values::Bool(a), Values::Bool(b)) => a.extend_from_slice(b),
            (Values::Str(a), Values::Str(b)) => a.extend_from_slice(b),
            _ => return false,
        }
        true
    }
}

/// One `infos/<name>` column: `values` holds `n_steps * prod(step_shape)` elements.
#[derive(Clone, Debug, PartialEq)]
pub struct InfoColumn {
    pub name: String,
    /// Shape of one step's entry (`[]` for a scalar per step, `[6]` for hopper's qpos).
    pub step_shape: Vec<u32>,
    pub values: Values,
}

impl InfoColumn {
    /// Elements per step.
    pub fn step_len(&self) -> usize {
        self.step_shape.iter().map(|&d| d as usize).product()
    }
}

/// A node of the `metadata/*` tree.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MetaNode {
    Group(BTreeMap<String, MetaNode>),
    Array(MetaArray),
}

/// A metadata dataset: any shape (`[]` for a scalar), any element type.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MetaArray {
    pub shape: Vec<u64>,
    pub values: Values,
}

/// Counts the arrays in a metadata tree, for summaries.
pub fn count_meta_arrays(tree: &BTreeMap<String, MetaNode>) -> usize {
    tree.values()
        .map(|n| match n {
            MetaNode::Group(g) => count_meta_arrays(g),
            MetaNode::Array(_) => 1,
        })
        .sum()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn dtype_codes_round_trip_and_strings_have_none() {
        for code in 0..11u8 {
            assert_eq!(DType::from_code(code).unwrap().code(), Some(code));
        }
        assert_eq!(DType::from_code(11), None);
        assert_eq!(DType::Str.code(), None);
    }

    #[test]
    fn metadata_tree_survives_msgpack() {
        let mut inner = BTreeMap::new();
        inner.insert(
            "weight".to_string(),
            MetaNode::Array(MetaArray {
                shape: vec![2, 2],
                values: Values::F32(vec![1.0, -2.5, 3.25, f32::MIN_POSITIVE]),
            }),
        );
        let mut tree = BTreeMap::new();
        tree.insert("policy".to_string(), MetaNode::Group(inner));
        tree.insert(
            "algorithm".to_string(),
            MetaNode::Array(MetaArray {
                shape: vec![],
                values: Values::Str(vec!["SAC".into()]),
            }),
        );
        let bytes = rmp_serde::to_vec_named(&tree).unwrap();
        let back: BTreeMap<String, MetaNode> = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(back, tree);
        assert_eq!(count_meta_arrays(&tree), 2);
    }
}

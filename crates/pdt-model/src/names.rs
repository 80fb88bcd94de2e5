//! Enums read by name. Config files, checkpoints and flags spell pdt's unit enums the way their
//! serde attributes say (`state-first`, `clip-each`), so [`parse_name`] reads a flag through
//! serde too: the names a flag takes are the ones a file takes, and no enum keeps a second
//! table of them by hand.

use std::cell::Cell;

use serde::de::{self, DeserializeOwned, IntoDeserializer, Visitor};

/// A name that is none of an enum's; it lists the ones there are.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} '{name}' ({})", known.join(", "))]
pub struct NameError {
    /// What the enum is, as a user would say it (`token order`).
    pub what: &'static str,
    pub name: String,
    pub known: &'static [&'static str],
}

/// `name` as one of `T`'s variants, spelled as serde spells it; `what` names `T` in the error.
pub fn parse_name<T: DeserializeOwned>(what: &'static str, name: &str) -> Result<T, NameError> {
    let known = Cell::new(&[][..]);
    T::deserialize(Probe {
        name,
        known: &known,
    })
    .map_err(|_| NameError {
        what,
        name: name.to_string(),
        known: known.get(),
    })
}

/// Every name of `T`'s variants, in declaration order (what `--help` lists).
pub fn names<T: DeserializeOwned>() -> &'static [&'static str] {
    let known = Cell::new(&[][..]);
    let _ = T::deserialize(Probe {
        name: "",
        known: &known,
    });
    known.get()
}

/// Hands `name` to an enum's deserializer as its variant, and keeps the variant list serde
/// passes along: the only place serde says which names an enum has.
struct Probe<'a> {
    name: &'a str,
    known: &'a Cell<&'static [&'static str]>,
}

impl<'de> de::Deserializer<'de> for Probe<'_> {
    type Error = de::value::Error;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, Self::Error> {
        visitor.visit_str(self.name)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _enum: &'static str,
        variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, Self::Error> {
        self.known.set(variants);
        visitor.visit_enum(self.name.into_deserializer())
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map struct identifier
        ignored_any
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, PartialEq, serde::Deserialize)]
    #[serde(rename_all = "kebab-case")]
    enum Colour {
        DeepRed,
        Blue,
    }

    #[test]
    fn names_are_serdes_and_an_unknown_one_lists_them() {
        assert_eq!(
            parse_name::<Colour>("colour", "deep-red"),
            Ok(Colour::DeepRed)
        );
        assert_eq!(parse_name::<Colour>("colour", "blue"), Ok(Colour::Blue));
        assert_eq!(names::<Colour>(), ["deep-red", "blue"]);
        let err = parse_name::<Colour>("colour", "DeepRed").unwrap_err();
        assert_eq!(err.to_string(), "unknown colour 'DeepRed' (deep-red, blue)");
    }

    #[test]
    fn the_models_enums_name_what_they_take() {
        let err = |e: NameError| e.to_string();
        assert_eq!(
            err("x".parse::<crate::TokenOrder>().unwrap_err()),
            "unknown token order 'x' (state-first, return-first)"
        );
        assert_eq!(
            err("x".parse::<crate::QkvInit>().unwrap_err()),
            "unknown qkv init 'x' (gpt2, xavier)"
        );
        assert_eq!("return-first".parse(), Ok(crate::TokenOrder::ReturnFirst));
    }
}

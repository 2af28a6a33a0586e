//! JSON documents read strictly: objects keep every key in order (so a repeated key is an error
//! rather than silently overwriting the first), and typed deserialisation reports the path of
//! the offending field (`network.hidden[1]`) instead of only a byte position.

use serde::de::{self, DeserializeOwned, DeserializeSeed, IntoDeserializer, MapAccess, SeqAccess};
use serde::{Deserialize, Deserializer};
use std::fmt;

/// A parsed JSON value whose objects keep all their entries in document order.
#[derive(Clone, Debug, PartialEq)]
pub(crate) enum StrictValue {
    Null,
    Bool(bool),
    Number(serde_json::Number),
    String(String),
    Array(Vec<StrictValue>),
    Object(Vec<(String, StrictValue)>),
}

impl StrictValue {
    /// A short description of the value's type, for error messages.
    pub(crate) fn kind(&self) -> &'static str {
        match self {
            StrictValue::Null => "null",
            StrictValue::Bool(_) => "a boolean",
            StrictValue::Number(_) => "a number",
            StrictValue::String(_) => "a string",
            StrictValue::Array(_) => "an array",
            StrictValue::Object(_) => "an object",
        }
    }
}

impl<'de> Deserialize<'de> for StrictValue {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> de::Visitor<'de> for V {
            type Value = StrictValue;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a JSON value")
            }
            fn visit_unit<E>(self) -> Result<StrictValue, E> {
                Ok(StrictValue::Null)
            }
            fn visit_none<E>(self) -> Result<StrictValue, E> {
                Ok(StrictValue::Null)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<StrictValue, D::Error> {
                StrictValue::deserialize(d)
            }
            fn visit_bool<E>(self, v: bool) -> Result<StrictValue, E> {
                Ok(StrictValue::Bool(v))
            }
            fn visit_u64<E>(self, v: u64) -> Result<StrictValue, E> {
                Ok(StrictValue::Number(v.into()))
            }
            fn visit_i64<E>(self, v: i64) -> Result<StrictValue, E> {
                Ok(StrictValue::Number(v.into()))
            }
            fn visit_f64<E: de::Error>(self, v: f64) -> Result<StrictValue, E> {
                serde_json::Number::from_f64(v)
                    .map(StrictValue::Number)
                    .ok_or_else(|| E::custom(format!("number {v} is not finite")))
            }
            fn visit_str<E>(self, v: &str) -> Result<StrictValue, E> {
                Ok(StrictValue::String(v.to_owned()))
            }
            fn visit_string<E>(self, v: String) -> Result<StrictValue, E> {
                Ok(StrictValue::String(v))
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<StrictValue, A::Error> {
                let mut items = Vec::new();
                while let Some(v) = seq.next_element()? {
                    items.push(v);
                }
                Ok(StrictValue::Array(items))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<StrictValue, A::Error> {
                let mut entries: Vec<(String, StrictValue)> = Vec::new();
                while let Some(key) = map.next_key::<String>()? {
                    if entries.iter().any(|(k, _)| *k == key) {
                        return Err(de::Error::custom(format!("key {key:?} appears twice")));
                    }
                    let value = map.next_value()?;
                    entries.push((key, value));
                }
                Ok(StrictValue::Object(entries))
            }
        }
        d.deserialize_any(V)
    }
}

/// A syntax error with its position (1-based line and column of the text parsed).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct SyntaxError {
    pub line: usize,
    pub column: usize,
    pub message: String,
}

/// Parses a JSON document strictly (repeated keys are errors).
pub(crate) fn parse(text: &str) -> Result<StrictValue, SyntaxError> {
    serde_json::from_str(text).map_err(|e| SyntaxError {
        line: e.line(),
        column: e.column(),
        message: strip_position(&e.to_string()),
    })
}

/// serde_json appends " at line L column C" to its messages; positions are reported separately.
fn strip_position(message: &str) -> String {
    match message.rfind(" at line ") {
        Some(i) => message[..i].to_owned(),
        None => message.to_owned(),
    }
}

/// A typed-deserialisation error at a path (`""` for the document itself).
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct PathError {
    pub path: Option<String>,
    pub message: String,
}

impl PathError {
    fn at(mut self, path: &str) -> Self {
        if self.path.is_none() {
            self.path = Some(path.to_owned());
        }
        self
    }
    /// The path, `""` for the root.
    pub(crate) fn path(&self) -> &str {
        self.path.as_deref().unwrap_or("")
    }
}

impl fmt::Display for PathError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for PathError {}

impl de::Error for PathError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        PathError {
            path: None,
            message: msg.to_string(),
        }
    }
}

/// Deserialises `T` from a strict value, naming the path of the first offending field.
pub(crate) fn from_strict<T: DeserializeOwned>(value: &StrictValue) -> Result<T, PathError> {
    T::deserialize(Tracked {
        value,
        path: String::new(),
    })
    .map_err(|e| e.at(""))
}

pub(crate) fn child_key(parent: &str, key: &str) -> String {
    if parent.is_empty() {
        key.to_owned()
    } else {
        format!("{parent}.{key}")
    }
}

pub(crate) fn child_index(parent: &str, index: usize) -> String {
    format!("{parent}[{index}]")
}

struct Tracked<'a> {
    value: &'a StrictValue,
    path: String,
}

impl<'de> Deserializer<'de> for Tracked<'_> {
    type Error = PathError;

    fn deserialize_any<V: de::Visitor<'de>>(self, visitor: V) -> Result<V::Value, PathError> {
        match self.value {
            StrictValue::Null => visitor.visit_unit(),
            StrictValue::Bool(b) => visitor.visit_bool(*b),
            StrictValue::Number(n) => {
                if let Some(u) = n.as_u64() {
                    visitor.visit_u64(u)
                } else if let Some(i) = n.as_i64() {
                    visitor.visit_i64(i)
                } else {
                    visitor.visit_f64(n.as_f64().unwrap_or(f64::NAN))
                }
            }
            StrictValue::String(s) => visitor.visit_str(s),
            StrictValue::Array(items) => visitor.visit_seq(Seq {
                items: items.iter(),
                index: 0,
                path: &self.path,
            }),
            StrictValue::Object(entries) => visitor.visit_map(Map {
                entries: entries.iter(),
                pending: None,
                path: &self.path,
            }),
        }
    }

    fn deserialize_option<V: de::Visitor<'de>>(self, visitor: V) -> Result<V::Value, PathError> {
        match self.value {
            StrictValue::Null => visitor.visit_none(),
            _ => visitor.visit_some(self),
        }
    }

    fn deserialize_newtype_struct<V: de::Visitor<'de>>(
        self,
        _name: &'static str,
        visitor: V,
    ) -> Result<V::Value, PathError> {
        visitor.visit_newtype_struct(self)
    }

    /// Only unit variants written as strings are supported (the spec's enums are all of that
    /// kind).
    fn deserialize_enum<V: de::Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, PathError> {
        match self.value {
            StrictValue::String(s) => visitor.visit_enum(s.as_str().into_deserializer()),
            other => Err(de::Error::custom(format!(
                "expected a string, found {}",
                other.kind()
            ))),
        }
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        unit unit_struct seq tuple tuple_struct map struct identifier ignored_any
    }
}

struct Seq<'a, 'p> {
    items: std::slice::Iter<'a, StrictValue>,
    index: usize,
    path: &'p str,
}

impl<'de> SeqAccess<'de> for Seq<'_, '_> {
    type Error = PathError;
    fn next_element_seed<T: DeserializeSeed<'de>>(
        &mut self,
        seed: T,
    ) -> Result<Option<T::Value>, PathError> {
        let Some(value) = self.items.next() else {
            return Ok(None);
        };
        let path = child_index(self.path, self.index);
        self.index += 1;
        seed.deserialize(Tracked {
            value,
            path: path.clone(),
        })
        .map(Some)
        .map_err(|e| e.at(&path))
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.items.len())
    }
}

struct Map<'a, 'p> {
    entries: std::slice::Iter<'a, (String, StrictValue)>,
    pending: Option<(String, &'a StrictValue)>,
    path: &'p str,
}

impl<'de> MapAccess<'de> for Map<'_, '_> {
    type Error = PathError;
    fn next_key_seed<K: DeserializeSeed<'de>>(
        &mut self,
        seed: K,
    ) -> Result<Option<K::Value>, PathError> {
        let Some((key, value)) = self.entries.next() else {
            return Ok(None);
        };
        let path = child_key(self.path, key);
        self.pending = Some((path.clone(), value));
        seed.deserialize(key.as_str().into_deserializer())
            .map(Some)
            .map_err(|e: PathError| e.at(&path))
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, PathError> {
        let Some((path, value)) = self.pending.take() else {
            return Err(de::Error::custom("a value was asked for before its key"));
        };
        seed.deserialize(Tracked {
            value,
            path: path.clone(),
        })
        .map_err(|e| e.at(&path))
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.entries.len())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Inner {
        hidden: Vec<usize>,
        #[serde(default)]
        flag: Option<bool>,
    }

    #[derive(Debug, Deserialize, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct Outer {
        network: Inner,
        act: ofm_dsl::network::Activation,
    }

    fn err(text: &str) -> PathError {
        from_strict::<Outer>(&parse(text).unwrap()).unwrap_err()
    }

    #[test]
    fn paths_name_the_offending_field() {
        let ok: Outer =
            from_strict(&parse(r#"{"network": {"hidden": [1, 2]}, "act": "tanh"}"#).unwrap())
                .unwrap();
        assert_eq!(ok.network.hidden, vec![1, 2]);
        let e = err(r#"{"network": {"hidden": [1, "a"]}, "act": "relu"}"#);
        assert_eq!(e.path(), "network.hidden[1]");
        let e = err(r#"{"network": {"hiden": [1]}, "act": "relu"}"#);
        assert_eq!(e.path(), "network.hiden");
        assert!(e.message.contains("unknown field"), "{}", e.message);
        let e = err(r#"{"network": {"hidden": [1], "flag": 3}, "act": "relu"}"#);
        assert_eq!(e.path(), "network.flag");
        let e = err(r#"{"network": {"hidden": [1]}, "act": "swish"}"#);
        assert_eq!(e.path(), "act");
        let e = err(r#"{"network": {}, "act": "relu"}"#);
        assert_eq!(e.path(), "network");
        assert!(
            e.message.contains("missing field `hidden`"),
            "{}",
            e.message
        );
    }

    #[test]
    fn repeated_keys_are_syntax_errors_with_a_position() {
        let e = parse("{\"a\": 1,\n \"a\": 2}").unwrap_err();
        assert_eq!(e.line, 2);
        assert!(e.message.contains("appears twice"), "{}", e.message);
        assert!(!e.message.contains("at line"), "{}", e.message);
    }
}

//! JSON written whole and without losing a number. `serde_json` writes
//! NaN and ±∞ as `null`, silently, so a report could say "no value" where
//! the computation failed. [`check`] walks the value as a serializer and
//! names the first non-finite number by its path (`frames[12].icp.rmse_m`);
//! [`write_json`] checks, then writes through the atomic writer.

use std::path::{Path, PathBuf};

use serde::ser::{self, Serialize};

/// The first non-finite number found, and where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NotFinite {
    #[error("{path} is {value}, which JSON cannot hold")]
    Number { path: String, value: f64 },
    #[error("{0}")]
    Other(String),
}

impl NotFinite {
    /// The same problem, found inside `part` (its path prefixed).
    pub fn within(self, part: &str) -> Self {
        match self {
            NotFinite::Number { path, value } => NotFinite::Number {
                path: if path == "the value" {
                    part.to_owned()
                } else if path.starts_with('[') {
                    format!("{part}{path}")
                } else {
                    format!("{part}.{path}")
                },
                value,
            },
            NotFinite::Other(problem) => NotFinite::Other(format!("{part}: {problem}")),
        }
    }
}

impl ser::Error for NotFinite {
    fn custom<T: std::fmt::Display>(msg: T) -> Self {
        NotFinite::Other(msg.to_string())
    }
}

/// A JSON file that could not be written.
#[derive(Debug, thiserror::Error)]
pub enum JsonError {
    #[error("cannot write {}: {problem}", path.display())]
    NotFinite {
        path: PathBuf,
        #[source]
        problem: NotFinite,
    },
    #[error(transparent)]
    Write(#[from] super::WriteError),
}

/// Writes `value` as pretty JSON to `path`, atomically, streamed (a long
/// session's frames come from their log, never all in memory); a number
/// JSON cannot hold is an error naming where it is, not a silent `null`.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<(), JsonError> {
    check(value).map_err(|problem| JsonError::NotFinite {
        path: path.to_owned(),
        problem,
    })?;
    super::write_atomically_with(path, |w| {
        serde_json::to_writer_pretty(&mut *w, value).map_err(std::io::Error::from)?;
        w.write_all(b"\n")
    })?;
    Ok(())
}

/// For an `Option` field of a file kinectd reads back (`#[serde(deserialize_with =
/// "crate::io::json::required")]`): the field must be there, `null` or a
/// value. serde would otherwise read a missing `Option` field, or one
/// renamed, as `None`, silently.
pub fn required<'de, D, T>(deserializer: D) -> Result<Option<T>, D::Error>
where
    D: serde::Deserializer<'de>,
    T: serde::Deserialize<'de>,
{
    <Option<T> as serde::Deserialize>::deserialize(deserializer)
}

/// For an `f64` field that may rightly be infinite (`#[serde(with =
/// "crate::io::json::unbounded")]`), such as the condition number of a
/// singular matrix: a finite value is written as a number, +∞ as the
/// string `"inf"` (−∞ `"-inf"`, NaN `"nan"`), and both read back. The
/// field's documentation says it may be a string.
pub mod unbounded {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        match *v {
            v if v.is_finite() => s.serialize_f64(v),
            v if v.is_nan() => s.serialize_str("nan"),
            v if v > 0.0 => s.serialize_str("inf"),
            _ => s.serialize_str("-inf"),
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Number {
            Finite(f64),
            Named(String),
        }
        match Number::deserialize(d)? {
            Number::Finite(v) => Ok(v),
            Number::Named(name) => match name.as_str() {
                "inf" => Ok(f64::INFINITY),
                "-inf" => Ok(f64::NEG_INFINITY),
                "nan" => Ok(f64::NAN),
                other => Err(serde::de::Error::custom(format!(
                    "{other:?} is neither a number nor \"inf\", \"-inf\" or \"nan\""
                ))),
            },
        }
    }
}

/// Ok when every number in `value` is finite.
pub fn check<T: Serialize + ?Sized>(value: &T) -> Result<(), NotFinite> {
    value.serialize(&mut Walker { path: Vec::new() })
}

struct Walker {
    path: Vec<String>,
}

impl Walker {
    fn number(&self, v: f64) -> Result<(), NotFinite> {
        if v.is_finite() {
            return Ok(());
        }
        let mut path = String::new();
        for p in &self.path {
            if !p.starts_with('[') && !path.is_empty() {
                path.push('.');
            }
            path.push_str(p);
        }
        Err(NotFinite::Number {
            path: if path.is_empty() {
                "the value".into()
            } else {
                path
            },
            value: v,
        })
    }

    fn within<T: Serialize + ?Sized>(&mut self, name: String, value: &T) -> Result<(), NotFinite> {
        self.path.push(name);
        let r = value.serialize(&mut *self);
        self.path.pop();
        r
    }
}

/// A sequence, tuple, map or struct being walked: its elements by index.
struct Compound<'a> {
    walker: &'a mut Walker,
    index: usize,
}

impl Compound<'_> {
    fn element<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), NotFinite> {
        let i = self.index;
        self.index += 1;
        self.walker.within(format!("[{i}]"), value)
    }
}

macro_rules! ignore {
    ($($method:ident: $ty:ty),* $(,)?) => {
        $(fn $method(self, _: $ty) -> Result<(), NotFinite> { Ok(()) })*
    };
}

impl<'a> ser::Serializer for &'a mut Walker {
    type Ok = ();
    type Error = NotFinite;
    type SerializeSeq = Compound<'a>;
    type SerializeTuple = Compound<'a>;
    type SerializeTupleStruct = Compound<'a>;
    type SerializeTupleVariant = Compound<'a>;
    type SerializeMap = Compound<'a>;
    type SerializeStruct = Compound<'a>;
    type SerializeStructVariant = Compound<'a>;

    ignore!(
        serialize_bool: bool,
        serialize_i8: i8,
        serialize_i16: i16,
        serialize_i32: i32,
        serialize_i64: i64,
        serialize_i128: i128,
        serialize_u8: u8,
        serialize_u16: u16,
        serialize_u32: u32,
        serialize_u64: u64,
        serialize_u128: u128,
        serialize_char: char,
        serialize_str: &str,
        serialize_bytes: &[u8],
        serialize_unit_struct: &'static str,
    );

    fn serialize_f32(self, v: f32) -> Result<(), NotFinite> {
        self.number(f64::from(v))
    }

    fn serialize_f64(self, v: f64) -> Result<(), NotFinite> {
        self.number(v)
    }

    fn serialize_none(self) -> Result<(), NotFinite> {
        Ok(())
    }

    fn serialize_some<T: Serialize + ?Sized>(self, value: &T) -> Result<(), NotFinite> {
        value.serialize(self)
    }

    fn serialize_unit(self) -> Result<(), NotFinite> {
        Ok(())
    }

    fn serialize_unit_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
    ) -> Result<(), NotFinite> {
        Ok(())
    }

    fn serialize_newtype_struct<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        value: &T,
    ) -> Result<(), NotFinite> {
        value.serialize(self)
    }

    fn serialize_newtype_variant<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        _: u32,
        variant: &'static str,
        value: &T,
    ) -> Result<(), NotFinite> {
        self.within(variant.to_owned(), value)
    }

    fn serialize_seq(self, _: Option<usize>) -> Result<Compound<'a>, NotFinite> {
        Ok(Compound {
            walker: self,
            index: 0,
        })
    }

    fn serialize_tuple(self, len: usize) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(Some(len))
    }

    fn serialize_tuple_struct(
        self,
        _: &'static str,
        len: usize,
    ) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(Some(len))
    }

    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        len: usize,
    ) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(Some(len))
    }

    fn serialize_map(self, len: Option<usize>) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(len)
    }

    fn serialize_struct(self, _: &'static str, len: usize) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(Some(len))
    }

    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        _: &'static str,
        len: usize,
    ) -> Result<Compound<'a>, NotFinite> {
        self.serialize_seq(Some(len))
    }
}

macro_rules! elements {
    ($($trait:ident :: $method:ident),* $(,)?) => {
        $(impl ser::$trait for Compound<'_> {
            type Ok = ();
            type Error = NotFinite;
            fn $method<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), NotFinite> {
                self.element(value)
            }
            fn end(self) -> Result<(), NotFinite> {
                Ok(())
            }
        })*
    };
}

elements!(
    SerializeSeq::serialize_element,
    SerializeTuple::serialize_element,
    SerializeTupleStruct::serialize_field,
    SerializeTupleVariant::serialize_field,
);

impl ser::SerializeMap for Compound<'_> {
    type Ok = ();
    type Error = NotFinite;

    /// Keys hold no numbers JSON would lose (they become strings).
    fn serialize_key<T: Serialize + ?Sized>(&mut self, _: &T) -> Result<(), NotFinite> {
        Ok(())
    }

    fn serialize_value<T: Serialize + ?Sized>(&mut self, value: &T) -> Result<(), NotFinite> {
        self.element(value)
    }

    fn end(self) -> Result<(), NotFinite> {
        Ok(())
    }
}

macro_rules! fields {
    ($($trait:ident),* $(,)?) => {
        $(impl ser::$trait for Compound<'_> {
            type Ok = ();
            type Error = NotFinite;
            fn serialize_field<T: Serialize + ?Sized>(
                &mut self,
                name: &'static str,
                value: &T,
            ) -> Result<(), NotFinite> {
                self.walker.within(name.to_owned(), value)
            }
            fn end(self) -> Result<(), NotFinite> {
                Ok(())
            }
        })*
    };
}

fields!(SerializeStruct, SerializeStructVariant);

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Serialize;

    #[derive(Serialize)]
    struct Icp {
        rmse_m: f64,
    }

    #[derive(Serialize)]
    struct Frame {
        index: usize,
        icp: Option<Icp>,
        sigma: [f64; 3],
    }

    #[derive(Serialize)]
    struct Report {
        fps: f32,
        frames: Vec<Frame>,
    }

    fn report(rmse: f64, sigma: f64) -> Report {
        Report {
            fps: 30.0,
            frames: (0..3)
                .map(|index| Frame {
                    index,
                    icp: (index > 0).then_some(Icp {
                        rmse_m: if index == 2 { rmse } else { 0.01 },
                    }),
                    sigma: [0.0, if index == 1 { sigma } else { 1.0 }, 2.0],
                })
                .collect(),
        }
    }

    #[test]
    fn finite_values_pass_and_the_first_nan_is_named_by_its_path() {
        assert_eq!(check(&report(0.002, 1.0)), Ok(()));
        let e = check(&report(f64::NAN, 1.0)).unwrap_err();
        assert!(
            matches!(&e, NotFinite::Number { path, value } if path == "frames[2].icp.rmse_m" && value.is_nan()),
            "{e:?}"
        );
        let e = check(&report(0.002, f64::INFINITY)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "frames[1].sigma[1] is inf, which JSON cannot hold"
        );
        let e = check(&Report {
            fps: f32::NAN,
            frames: vec![],
        })
        .unwrap_err();
        assert!(e.to_string().starts_with("fps is NaN"), "{e}");
    }

    #[test]
    fn json_values_and_maps_are_walked_too() {
        let mut m = std::collections::BTreeMap::new();
        m.insert("a", vec![1.0, f64::NEG_INFINITY]);
        assert_eq!(
            check(&m).unwrap_err().to_string(),
            "[0][1] is -inf, which JSON cannot hold"
        );
        assert_eq!(check(&serde_json::json!({"x": [1.5, null]})), Ok(()));
    }
}

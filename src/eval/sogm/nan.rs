//! Scores read back as serde_json wrote them: it writes a NaN (an AP over steps without a
//! positive pixel, an IoU of a class never seen) as `null`, which a plain `f64` refuses, so
//! these read `null` as NaN, alone and inside the lists and maps of a result.

use serde::{Deserialize, Deserializer};
use std::collections::BTreeMap;

/// One number, `null` read as NaN.
struct Num(f64);

impl<'de> Deserialize<'de> for Num {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Num, D::Error> {
        one(d).map(Num)
    }
}

pub(super) fn one<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
}

/// A score an older result does not hold: unknown, not zero.
pub(super) fn missing() -> f64 {
    f64::NAN
}

pub(super) fn list<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
    Ok(Vec::<Num>::deserialize(d)?
        .into_iter()
        .map(|n| n.0)
        .collect())
}

pub(super) fn pairs<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[f64; 2]>, D::Error> {
    Ok(Vec::<[Num; 2]>::deserialize(d)?
        .into_iter()
        .map(|[a, b]| [a.0, b.0])
        .collect())
}

pub(super) fn triples<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<[f64; 3]>, D::Error> {
    Ok(Vec::<[Num; 3]>::deserialize(d)?
        .into_iter()
        .map(|[a, b, c]| [a.0, b.0, c.0])
        .collect())
}

pub(super) fn map<'de, D: Deserializer<'de>>(d: D) -> Result<BTreeMap<String, f64>, D::Error> {
    Ok(BTreeMap::<String, Num>::deserialize(d)?
        .into_iter()
        .map(|(k, n)| (k, n.0))
        .collect())
}

pub(super) fn map_or_none<'de, D: Deserializer<'de>>(
    d: D,
) -> Result<Option<BTreeMap<String, f64>>, D::Error> {
    Ok(Option::<BTreeMap<String, Num>>::deserialize(d)?
        .map(|m| m.into_iter().map(|(k, n)| (k, n.0)).collect()))
}

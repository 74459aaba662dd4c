//! The file's forms of the config fields that parse into richer types, each written back as
//! read, so `--print-config` (and with it every run's hash) stays the same.

pub(super) mod dtw_band {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(band: &Option<usize>, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_i64(band.map_or(-1, |b| b as i64))
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<Option<usize>, D::Error> {
        match i64::deserialize(d)? {
            -1 => Ok(None),
            b if b >= 0 => Ok(Some(b as usize)),
            b => Err(D::Error::custom(format!("must be -1 (unconstrained) or a radius >= 0, got {b}"))),
        }
    }
}

pub(super) mod learner_mode {
    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    use super::super::LearnerMode;

    pub fn serialize<S: Serializer>(mode: &LearnerMode, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_u64(match mode {
            LearnerMode::InProcess => 1,
            LearnerMode::Service => 0,
        })
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<LearnerMode, D::Error> {
        match u64::deserialize(d)? {
            1 => Ok(LearnerMode::InProcess),
            0 => Ok(LearnerMode::Service),
            n => Err(D::Error::custom(format!("must be 1 (environment in process) or 0 (serve actor processes), got {n}"))),
        }
    }
}

pub(super) mod listen {
    use std::net::SocketAddr;

    use serde::{de::Error, Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(addr: &SocketAddr, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(addr)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<SocketAddr, D::Error> {
        let text = String::deserialize(d)?;
        text.parse().map_err(|_| D::Error::custom(format!("must be an address like 127.0.0.1:50051, got {text}")))
    }
}

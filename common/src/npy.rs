//! A minimal `.npy` / `.npz` codec: exactly the dtypes the demo files use (`<f8`, `<i8`, `|b1`,
//! `<U…`), C order, format versions 1.0–3.0. Reading checks every header field and length and
//! reports what is wrong instead of panicking.

use std::io::{Read, Seek, Write};

/// The values of one array.
#[derive(Debug, Clone, PartialEq)]
pub enum Data {
    F64(Vec<f64>),
    I64(Vec<i64>),
    Bool(Vec<bool>),
    /// A 0-d unicode string.
    Str(String),
}

/// An n-dimensional array: its shape and its values in C order.
#[derive(Debug, Clone, PartialEq)]
pub struct Array {
    pub shape: Vec<usize>,
    pub data: Data,
}

/// What can be wrong with an `.npy` member.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum NpyError {
    #[error("not an .npy array (bad magic)")]
    Magic,
    #[error("unsupported .npy format version {0}.{1}")]
    Version(u8, u8),
    #[error("truncated .npy data: {0}")]
    Truncated(&'static str),
    #[error("bad .npy header: {0}")]
    Header(String),
    #[error("unsupported dtype '{0}' (expected <f8, <i8, |b1 or <U)")]
    Dtype(String),
    #[error("Fortran-ordered arrays are not supported")]
    FortranOrder,
    #[error("data holds {got} bytes, shape {shape:?} of {dtype} needs {expected}")]
    Length { shape: Vec<usize>, dtype: String, expected: usize, got: usize },
}

impl Array {
    pub fn f64(shape: Vec<usize>, v: Vec<f64>) -> Self {
        Array { shape, data: Data::F64(v) }
    }
    pub fn i64(shape: Vec<usize>, v: Vec<i64>) -> Self {
        Array { shape, data: Data::I64(v) }
    }
    pub fn bool(shape: Vec<usize>, v: Vec<bool>) -> Self {
        Array { shape, data: Data::Bool(v) }
    }
    pub fn str(s: &str) -> Self {
        Array { shape: vec![], data: Data::Str(s.to_owned()) }
    }

    fn descr(&self) -> String {
        match &self.data {
            Data::F64(_) => "<f8".into(),
            Data::I64(_) => "<i8".into(),
            Data::Bool(_) => "|b1".into(),
            Data::Str(s) => format!("<U{}", s.chars().count().max(1)),
        }
    }

    /// The `.npy` bytes of this array (format 1.0).
    pub fn to_npy(&self) -> Vec<u8> {
        let shape = match self.shape.len() {
            0 => "()".to_owned(),
            1 => format!("({},)", self.shape[0]),
            _ => format!("({})", self.shape.iter().map(usize::to_string).collect::<Vec<_>>().join(", ")),
        };
        let mut header =
            format!("{{'descr': '{}', 'fortran_order': False, 'shape': {}, }}", self.descr(), shape);
        // Magic (6) + version (2) + length (2) + header + '\n' is a multiple of 64.
        while (10 + header.len() + 1) % 64 != 0 {
            header.push(' ');
        }
        header.push('\n');
        let mut out = b"\x93NUMPY\x01\x00".to_vec();
        out.extend((header.len() as u16).to_le_bytes());
        out.extend(header.as_bytes());
        match &self.data {
            Data::F64(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            Data::I64(v) => v.iter().for_each(|x| out.extend(x.to_le_bytes())),
            Data::Bool(v) => out.extend(v.iter().map(|&b| b as u8)),
            Data::Str(s) => {
                let n = s.chars().count().max(1);
                let mut chars: Vec<u32> = s.chars().map(u32::from).collect();
                chars.resize(n, 0);
                chars.iter().for_each(|c| out.extend(c.to_le_bytes()));
            }
        }
        out
    }

    /// Parses `.npy` bytes.
    pub fn from_npy(bytes: &[u8]) -> Result<Self, NpyError> {
        if bytes.len() < 10 {
            return Err(NpyError::Truncated("shorter than the .npy preamble"));
        }
        if &bytes[..6] != b"\x93NUMPY" {
            return Err(NpyError::Magic);
        }
        let (major, minor) = (bytes[6], bytes[7]);
        let (len, start) = match major {
            1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
            2 | 3 if bytes.len() >= 12 => {
                (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12)
            }
            2 | 3 => return Err(NpyError::Truncated("shorter than the .npy preamble")),
            _ => return Err(NpyError::Version(major, minor)),
        };
        let header = bytes
            .get(start..start + len)
            .ok_or(NpyError::Truncated("header runs past the end"))?;
        let header = std::str::from_utf8(header).map_err(|_| NpyError::Header("not UTF-8".into()))?;
        let (descr, fortran, shape) = parse_header(header)?;
        if fortran {
            return Err(NpyError::FortranOrder);
        }
        let body = &bytes[start + len..];
        let count = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        let count = count.ok_or_else(|| NpyError::Header(format!("shape {shape:?} overflows")))?;
        let item = match descr.as_str() {
            "<f8" | "<i8" => 8,
            "|b1" => 1,
            d if d.starts_with("<U") => {
                let n: usize = d[2..].parse().map_err(|_| NpyError::Dtype(descr.clone()))?;
                4 * n
            }
            _ => return Err(NpyError::Dtype(descr)),
        };
        let expected = count.checked_mul(item).unwrap_or(usize::MAX);
        if body.len() != expected {
            return Err(NpyError::Length { shape, dtype: descr, expected, got: body.len() });
        }
        let words = |b: &[u8]| -> Vec<[u8; 8]> {
            b.chunks_exact(8).map(|c| [c[0], c[1], c[2], c[3], c[4], c[5], c[6], c[7]]).collect()
        };
        let data = match descr.as_str() {
            "<f8" => Data::F64(words(body).into_iter().map(f64::from_le_bytes).collect()),
            "<i8" => Data::I64(words(body).into_iter().map(i64::from_le_bytes).collect()),
            "|b1" => Data::Bool(body.iter().map(|&b| b != 0).collect()),
            _ => {
                if !shape.is_empty() {
                    return Err(NpyError::Header("only 0-d strings are supported".into()));
                }
                let s: String = body
                    .chunks_exact(4)
                    .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                    .take_while(|&c| c != 0)
                    .map(|c| char::from_u32(c).unwrap_or('\u{fffd}'))
                    .collect();
                Data::Str(s)
            }
        };
        Ok(Array { shape, data })
    }
}

/// Parses `{'descr': '<f8', 'fortran_order': False, 'shape': (3, 2), }`.
fn parse_header(h: &str) -> Result<(String, bool, Vec<usize>), NpyError> {
    let field = |key: &str| -> Result<&str, NpyError> {
        let at = h.find(&format!("'{key}':")).ok_or_else(|| NpyError::Header(format!("no '{key}'")))?;
        Ok(h[at + key.len() + 3..].trim_start())
    };
    let descr = field("descr")?;
    let descr = descr
        .strip_prefix('\'')
        .and_then(|d| d.split('\'').next())
        .ok_or_else(|| NpyError::Header("descr is not a string".into()))?
        .to_owned();
    let fortran = match field("fortran_order")? {
        f if f.starts_with("False") => false,
        f if f.starts_with("True") => true,
        _ => return Err(NpyError::Header("fortran_order is not a bool".into())),
    };
    let shape = field("shape")?;
    let inner = shape
        .strip_prefix('(')
        .and_then(|s| s.split(')').next())
        .ok_or_else(|| NpyError::Header("shape is not a tuple".into()))?;
    let shape = inner
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse::<usize>().map_err(|_| NpyError::Header(format!("bad dimension '{s}'"))))
        .collect::<Result<Vec<_>, _>>()?;
    Ok((descr, fortran, shape))
}

/// Writes named arrays as an uncompressed `.npz` (what `numpy.savez` writes).
pub fn write_npz<W: Write + Seek>(w: W, arrays: &[(&str, Array)]) -> zip::result::ZipResult<()> {
    let mut zip = zip::ZipWriter::new(w);
    let options = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Stored);
    for (name, array) in arrays {
        zip.start_file(format!("{name}.npy"), options)?;
        zip.write_all(&array.to_npy())?;
    }
    zip.finish()?;
    Ok(())
}

/// Reads every `.npy` member of an `.npz` (stored or deflated), by name without `.npy`.
/// `max_member` bounds each member's declared size, so a hostile file cannot exhaust memory.
pub fn read_npz<R: Read + Seek>(
    r: R,
    max_member: u64,
) -> Result<Vec<(String, Result<Array, NpyError>)>, zip::result::ZipError> {
    let mut zip = zip::ZipArchive::new(r)?;
    let mut out = Vec::with_capacity(zip.len());
    for i in 0..zip.len() {
        let mut f = zip.by_index(i)?;
        let Some(name) = f.name().strip_suffix(".npy").map(str::to_owned) else { continue };
        if f.size() > max_member {
            out.push((name, Err(NpyError::Header(format!("member of {} bytes is too large", f.size())))));
            continue;
        }
        let mut bytes = Vec::with_capacity(f.size() as usize);
        f.read_to_end(&mut bytes)?;
        out.push((name, Array::from_npy(&bytes)));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every supported dtype survives a write and a read, header padded to 64 bytes.
    #[test]
    fn round_trip() {
        for a in [
            Array::f64(vec![2, 3], vec![1.0, -2.5, 3.0, f64::MAX, 0.0, 1e-300]),
            Array::i64(vec![3], vec![1, -2, i64::MAX]),
            Array::bool(vec![2], vec![true, false]),
            Array::str("fetch_reach"),
        ] {
            let bytes = a.to_npy();
            let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
            assert_eq!((10 + header_len) % 64, 0);
            assert_eq!(Array::from_npy(&bytes), Ok(a));
        }
    }

    /// Truncated data and unknown dtypes are errors that say so.
    #[test]
    fn bad_bytes_are_errors() {
        let mut bytes = Array::f64(vec![2], vec![1.0, 2.0]).to_npy();
        bytes.pop();
        assert!(matches!(Array::from_npy(&bytes), Err(NpyError::Length { expected: 16, got: 15, .. })));
        assert_eq!(Array::from_npy(b"\x93NUMP"), Err(NpyError::Truncated("shorter than the .npy preamble")));
        let mut f4 = Array::f64(vec![1], vec![1.0]).to_npy();
        let at = f4.windows(3).position(|w| w == b"<f8").expect("descr");
        f4[at + 2] = b'4';
        assert_eq!(Array::from_npy(&f4), Err(NpyError::Dtype("<f4".into())));
    }
}

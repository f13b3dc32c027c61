//! A reader for MATLAB Level 5 `.mat` files: numeric, char, cell and struct arrays, plain or
//! zlib-compressed (`miCOMPRESSED`), as written by MATLAB and by scipy's `savemat` (whose header
//! text differs from MATLAB's; only the version and endian fields are checked).
//! Decompression is capped so a corrupt or hostile file cannot exhaust memory.

use std::io::Read;

/// Most bytes all compressed variables of a file may inflate to together, at most
/// [`MAX_RATIO`] times the file's size: a corrupt or hostile file cannot exhaust memory.
pub const MAX_INFLATED: u64 = 4 << 30;
/// Largest inflation ratio accepted (zlib compresses MATLAB's arrays far less).
pub const MAX_RATIO: u64 = 256;
/// Deepest nesting of cells and structs accepted (a hostile file could otherwise overflow the stack).
pub const MAX_DEPTH: usize = 32;

/// A MATLAB value.
#[derive(Clone, Debug, PartialEq)]
pub enum Value {
    /// A numeric array converted to f64, column-major, with its dimensions.
    Numeric {
        /// Dimensions.
        dims: Vec<usize>,
        /// Values, column-major.
        data: Vec<f64>,
    },
    /// A char array: one string per row.
    Char {
        /// Dimensions.
        dims: Vec<usize>,
        /// Rows as strings.
        rows: Vec<String>,
    },
    /// A cell array, column-major.
    Cell {
        /// Dimensions.
        dims: Vec<usize>,
        /// Elements.
        items: Vec<Value>,
    },
    /// A struct array: field names and, per element, one value per field.
    Struct {
        /// Dimensions.
        dims: Vec<usize>,
        /// Field names.
        fields: Vec<String>,
        /// `elems[e][f]`.
        elems: Vec<Vec<Value>>,
    },
    /// An empty or unsupported (e.g. sparse, object) array.
    Empty,
}

impl Value {
    /// Field `name` of the first element of a struct.
    pub fn field(&self, name: &str) -> Option<&Value> {
        match self {
            Value::Struct { fields, elems, .. } => {
                let i = fields.iter().position(|f| f == name)?;
                elems.first().map(|e| &e[i])
            }
            _ => None,
        }
    }

    /// The strings of a cell of char arrays (or of a char matrix, one per row).
    pub fn strings(&self) -> Option<Vec<String>> {
        match self {
            Value::Cell { items, .. } => items
                .iter()
                .map(|v| match v {
                    Value::Char { rows, .. } => Some(rows.join("")),
                    Value::Empty => Some(String::new()),
                    _ => None,
                })
                .collect(),
            Value::Char { rows, .. } => Some(rows.clone()),
            _ => None,
        }
    }

    /// A numeric array's dimensions and data.
    pub fn numeric(&self) -> Option<(&[usize], &[f64])> {
        match self {
            Value::Numeric { dims, data } => Some((dims, data)),
            _ => None,
        }
    }
}

/// Why a file could not be parsed.
#[derive(Debug, thiserror::Error)]
#[error("not a readable MAT v5 file: {0}")]
pub struct MatError(pub String);

fn err<T>(msg: impl Into<String>) -> Result<T, MatError> {
    Err(MatError(msg.into()))
}

const MI_INT8: u32 = 1;
const MI_UINT8: u32 = 2;
const MI_INT16: u32 = 3;
const MI_UINT16: u32 = 4;
const MI_INT32: u32 = 5;
const MI_UINT32: u32 = 6;
const MI_SINGLE: u32 = 7;
const MI_DOUBLE: u32 = 9;
const MI_INT64: u32 = 12;
const MI_UINT64: u32 = 13;
const MI_MATRIX: u32 = 14;
const MI_COMPRESSED: u32 = 15;
const MI_UTF8: u32 = 16;
const MI_UTF16: u32 = 17;
const MI_UTF32: u32 = 18;

const MX_CELL: u8 = 1;
const MX_STRUCT: u8 = 2;
const MX_CHAR: u8 = 4;

/// Parses a whole file into its named top-level variables.
pub fn parse(bytes: &[u8]) -> Result<Vec<(String, Value)>, MatError> {
    if bytes.len() < 128 {
        return err("shorter than the 128-byte header");
    }
    if &bytes[126..128] != b"IM" {
        return err(if &bytes[126..128] == b"MI" {
            "big-endian MAT files are not supported"
        } else {
            "no MAT v5 endian indicator (is it a v7.3/HDF5 or v4 file?)"
        });
    }
    let version = u16::from_le_bytes([bytes[124], bytes[125]]);
    if version != 0x0100 {
        return err(format!("version {version:#06x}, expected 0x0100 (MAT v5)"));
    }
    let mut out = Vec::new();
    let mut cur = Cursor { b: &bytes[128..], pos: 0 };
    let mut budget = MAX_INFLATED.min((bytes.len() as u64).saturating_mul(MAX_RATIO));
    while cur.remaining() >= 8 {
        let (ty, data) = cur.element()?;
        match ty {
            MI_MATRIX => out.push(parse_matrix(data, 0)?),
            MI_COMPRESSED => {
                let mut inflated = Vec::new();
                flate2::read::ZlibDecoder::new(data)
                    .take(budget + 1)
                    .read_to_end(&mut inflated)
                    .map_err(|e| MatError(format!("compressed variable does not inflate: {e}")))?;
                if inflated.len() as u64 > budget {
                    return err(format!(
                        "compressed variables inflate past {budget} bytes ({MAX_RATIO}x the file, at most {MAX_INFLATED}): corrupt or hostile"
                    ));
                }
                budget -= inflated.len() as u64;
                let mut inner = Cursor { b: &inflated, pos: 0 };
                while inner.remaining() >= 8 {
                    let (ty, data) = inner.element()?;
                    if ty == MI_MATRIX {
                        out.push(parse_matrix(data, 0)?);
                    }
                }
            }
            _ => {}
        }
    }
    Ok(out)
}

struct Cursor<'a> {
    b: &'a [u8],
    pos: usize,
}

impl<'a> Cursor<'a> {
    fn remaining(&self) -> usize {
        self.b.len() - self.pos
    }

    fn u32(&mut self) -> Result<u32, MatError> {
        if self.remaining() < 4 {
            return err("truncated tag");
        }
        let v = u32::from_le_bytes(self.b[self.pos..self.pos + 4].try_into().expect("4 bytes"));
        self.pos += 4;
        Ok(v)
    }

    /// One data element: (type, payload). Handles the small-element form and 8-byte padding.
    fn element(&mut self) -> Result<(u32, &'a [u8]), MatError> {
        let first = self.u32()?;
        if first >> 16 != 0 {
            let (ty, n) = (first & 0xFFFF, (first >> 16) as usize);
            if n > 4 || self.remaining() < 4 {
                return err("bad small data element");
            }
            let data = &self.b[self.pos..self.pos + n];
            self.pos += 4;
            return Ok((ty, data));
        }
        let n = self.u32()? as usize;
        if n > self.remaining() {
            return err(format!("element of {n} bytes at offset {} runs past the end (truncated file?)", self.pos));
        }
        let data = &self.b[self.pos..self.pos + n];
        self.pos += n;
        if first != MI_COMPRESSED {
            self.pos = (self.pos + 7) & !7;
            self.pos = self.pos.min(self.b.len());
        }
        Ok((first, data))
    }
}

fn numbers(ty: u32, d: &[u8]) -> Result<Vec<f64>, MatError> {
    macro_rules! conv {
        ($t:ty) => {
            d.chunks_exact(std::mem::size_of::<$t>())
                .map(|c| <$t>::from_le_bytes(c.try_into().expect("size")) as f64)
                .collect()
        };
    }
    Ok(match ty {
        MI_INT8 => d.iter().map(|&v| v as i8 as f64).collect(),
        MI_UINT8 | MI_UTF8 => d.iter().map(|&v| v as f64).collect(),
        MI_INT16 => conv!(i16),
        MI_UINT16 | MI_UTF16 => conv!(u16),
        MI_INT32 => conv!(i32),
        MI_UINT32 | MI_UTF32 => conv!(u32),
        MI_SINGLE => conv!(f32),
        MI_DOUBLE => conv!(f64),
        MI_INT64 => conv!(i64),
        MI_UINT64 => conv!(u64),
        other => return err(format!("unsupported numeric storage type {other}")),
    })
}

/// Parses the body of an miMATRIX element into (name, value); `depth` counts the cells and
/// structs it lies in.
fn parse_matrix(body: &[u8], depth: usize) -> Result<(String, Value), MatError> {
    if body.is_empty() {
        return Ok((String::new(), Value::Empty));
    }
    if depth > MAX_DEPTH {
        return err(format!("cells or structs nested deeper than {MAX_DEPTH}"));
    }
    let mut c = Cursor { b: body, pos: 0 };
    let (_, flags) = c.element()?;
    if flags.len() < 8 {
        return err("array flags too short");
    }
    let class = flags[0];
    let (_, dims_raw) = c.element()?;
    let dims: Vec<usize> = numbers(MI_INT32, dims_raw)?.into_iter().map(|v| v.max(0.0) as usize).collect();
    let (_, name_raw) = c.element()?;
    let name = String::from_utf8_lossy(name_raw).into_owned();
    let count = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    let Some(count) = count else {
        return err(format!("array {name:?} of dims {dims:?} overflows"));
    };
    // Every element takes at least 8 bytes: no count may promise more than the bytes present.
    let room = c.remaining() / 8;
    let value = match class {
        MX_CELL => {
            if count > room {
                return err(format!("cell {name:?} of {count} elements in {} bytes", c.remaining()));
            }
            let mut items = Vec::with_capacity(count);
            for _ in 0..count {
                let (ty, data) = c.element()?;
                if ty != MI_MATRIX {
                    return err("cell element is not a matrix");
                }
                items.push(parse_matrix(data, depth + 1)?.1);
            }
            Value::Cell { dims, items }
        }
        MX_STRUCT => {
            let (_, len_raw) = c.element()?;
            let flen = numbers(MI_INT32, len_raw)?.first().copied().unwrap_or(0.0) as usize;
            let (_, names_raw) = c.element()?;
            if flen == 0 {
                return err("struct with zero field-name length");
            }
            let fields: Vec<String> =
                names_raw.chunks(flen).map(|n| String::from_utf8_lossy(n).trim_end_matches('\0').to_string()).collect();
            if count.checked_mul(fields.len()).is_none_or(|n| n > c.remaining() / 8) {
                return err(format!("struct {name:?} of {count} × {} fields in {} bytes", fields.len(), c.remaining()));
            }
            let mut elems = Vec::with_capacity(count);
            for _ in 0..count {
                let mut vals = Vec::with_capacity(fields.len());
                for _ in 0..fields.len() {
                    let (ty, data) = c.element()?;
                    if ty != MI_MATRIX {
                        return err("struct field is not a matrix");
                    }
                    vals.push(parse_matrix(data, depth + 1)?.1);
                }
                elems.push(vals);
            }
            Value::Struct { dims, fields, elems }
        }
        MX_CHAR => {
            let (ty, data) = c.element()?;
            let codes = numbers(ty, data)?;
            let text: String = if ty == MI_UTF8 {
                String::from_utf8_lossy(data).into_owned()
            } else {
                codes.iter().map(|&v| char::from_u32(v as u32).unwrap_or('\u{FFFD}')).collect()
            };
            let chars: Vec<char> = text.chars().collect();
            let (r, k) = (dims.first().copied().unwrap_or(0), dims.get(1).copied().unwrap_or(0));
            if count != chars.len() || dims.len() > 2 {
                return err(format!("char array {name:?} of dims {dims:?} holds {} characters", chars.len()));
            }
            // Column-major: character (i, j) is at j * rows + i.
            let rows = (0..r).map(|i| (0..k).filter_map(|j| chars.get(j * r + i)).collect()).collect();
            Value::Char { dims, rows }
        }
        6..=15 => {
            let (ty, data) = c.element()?;
            let values = numbers(ty, data)?;
            if values.len() != count {
                return err(format!("numeric array {name:?} has {} values for dims {dims:?}", values.len()));
            }
            Value::Numeric { dims, data: values }
        }
        _ => Value::Empty,
    };
    Ok((name, value))
}

/// Writing MAT v5 files, for test fixtures and small exports (plain or compressed).
pub mod write {
    use std::io::Write;

    use super::*;

    fn pad8(v: &mut Vec<u8>) {
        while !v.len().is_multiple_of(8) {
            v.push(0);
        }
    }

    fn element(out: &mut Vec<u8>, ty: u32, data: &[u8]) {
        out.extend_from_slice(&ty.to_le_bytes());
        out.extend_from_slice(&(data.len() as u32).to_le_bytes());
        out.extend_from_slice(data);
        pad8(out);
    }

    fn matrix_body(name: &str, v: &Value) -> Vec<u8> {
        let mut b = Vec::new();
        let (class, dims): (u8, Vec<usize>) = match v {
            Value::Numeric { dims, .. } => (6, dims.clone()),
            Value::Char { dims, .. } => (MX_CHAR, dims.clone()),
            Value::Cell { dims, .. } => (MX_CELL, dims.clone()),
            Value::Struct { dims, .. } => (MX_STRUCT, dims.clone()),
            Value::Empty => (6, vec![0, 0]),
        };
        let mut flags = [0u8; 8];
        flags[0] = class;
        element(&mut b, MI_UINT32, &flags);
        let d: Vec<u8> = dims.iter().flat_map(|&x| (x as i32).to_le_bytes()).collect();
        element(&mut b, MI_INT32, &d);
        element(&mut b, MI_INT8, name.as_bytes());
        match v {
            Value::Numeric { data, .. } => {
                let d: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
                element(&mut b, MI_DOUBLE, &d);
            }
            Value::Char { dims, rows } => {
                let (r, k) = (dims[0], dims[1]);
                let chars: Vec<Vec<char>> = rows.iter().map(|s| s.chars().collect()).collect();
                let mut d = Vec::new();
                for j in 0..k {
                    for row in chars.iter().take(r) {
                        d.extend_from_slice(&(*row.get(j).unwrap_or(&' ') as u16).to_le_bytes());
                    }
                }
                element(&mut b, MI_UINT16, &d);
            }
            Value::Cell { items, .. } => {
                for it in items {
                    element(&mut b, MI_MATRIX, &matrix_body("", it));
                }
            }
            Value::Struct { fields, elems, .. } => {
                let flen = fields.iter().map(|f| f.len()).max().unwrap_or(0) + 1;
                element(&mut b, MI_INT32, &(flen as i32).to_le_bytes());
                let mut names = Vec::new();
                for f in fields {
                    let mut n = f.as_bytes().to_vec();
                    n.resize(flen, 0);
                    names.extend(n);
                }
                element(&mut b, MI_INT8, &names);
                for e in elems {
                    for fv in e {
                        element(&mut b, MI_MATRIX, &matrix_body("", fv));
                    }
                }
            }
            Value::Empty => element(&mut b, MI_DOUBLE, &[]),
        }
        b
    }

    /// A char row vector.
    pub fn string(s: &str) -> Value {
        Value::Char { dims: vec![1, s.chars().count()], rows: vec![s.to_string()] }
    }

    /// An N×1 cell of strings.
    pub fn cellstr(v: &[&str]) -> Value {
        Value::Cell { dims: vec![v.len(), 1], items: v.iter().map(|s| string(s)).collect() }
    }

    /// A rows×cols double matrix from column-major data.
    pub fn matrix(rows: usize, cols: usize, data: Vec<f64>) -> Value {
        Value::Numeric { dims: vec![rows, cols], data }
    }

    /// Serialises variables into a MAT v5 file; `header_text` lets tests mimic MATLAB or scipy.
    pub fn to_bytes(vars: &[(&str, Value)], compressed: bool, header_text: &str) -> Vec<u8> {
        let mut out = vec![b' '; 116];
        out[..header_text.len().min(116)].copy_from_slice(&header_text.as_bytes()[..header_text.len().min(116)]);
        out.extend_from_slice(&[0u8; 8]);
        out.extend_from_slice(&0x0100u16.to_le_bytes());
        out.extend_from_slice(b"IM");
        for (name, v) in vars {
            let mut el = Vec::new();
            element(&mut el, MI_MATRIX, &matrix_body(name, v));
            if compressed {
                let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::default());
                z.write_all(&el).expect("in-memory write");
                let z = z.finish().expect("in-memory write");
                out.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
                out.extend_from_slice(&(z.len() as u32).to_le_bytes());
                out.extend_from_slice(&z);
            } else {
                out.extend(el);
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::write::*;
    use super::*;

    #[test]
    fn round_trips_cells_strings_matrices_and_structs() {
        let s = Value::Struct {
            dims: vec![1, 1],
            fields: vec!["whichSet".into(), "dbImageFns".into(), "utmDb".into()],
            elems: vec![vec![string("test"), cellstr(&["a/1.jpg", "b/2.jpg"]), matrix(2, 2, vec![1.0, 2.0, 3.0, 4.0])]],
        };
        for compressed in [false, true] {
            for header in
                ["MATLAB 5.0 MAT-file, Platform: GLNXA64", "MATLAB 5.0 MAT-file Platform: posix, Created by scipy"]
            {
                let bytes =
                    to_bytes(&[("dbStruct", s.clone()), ("x", matrix(1, 3, vec![7.0, 8.0, 9.0]))], compressed, header);
                let vars = parse(&bytes).unwrap();
                assert_eq!(vars[0].0, "dbStruct");
                let db = &vars[0].1;
                assert_eq!(db.field("dbImageFns").unwrap().strings().unwrap(), vec!["a/1.jpg", "b/2.jpg"]);
                assert_eq!(db.field("whichSet").unwrap().strings().unwrap(), vec!["test"]);
                assert_eq!(db.field("utmDb").unwrap().numeric().unwrap().1, &[1.0, 2.0, 3.0, 4.0]);
                assert_eq!(vars[1].1.numeric().unwrap().0, &[1, 3]);
            }
        }
    }

    fn sample(compressed: bool) -> Vec<u8> {
        let s = Value::Struct {
            dims: vec![1, 1],
            fields: vec!["dbImageFns".into(), "utmDb".into()],
            elems: vec![vec![cellstr(&["a/1.jpg", "b/2.jpg"]), matrix(2, 2, vec![1.0, 2.0, 3.0, 4.0])]],
        };
        to_bytes(&[("dbStruct", s), ("x", matrix(1, 3, vec![7.0, 8.0, 9.0]))], compressed, "MATLAB 5.0 MAT-file")
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(400))]
        /// Flipped bytes, truncations and random bodies give a value or an error, never a
        /// panic, an abort or an allocation beyond the bytes present.
        #[test]
        fn mutated_and_random_files_never_panic(
            flips in proptest::collection::vec((proptest::prelude::any::<usize>(), proptest::prelude::any::<u8>()), 0..8),
            cut in proptest::prelude::any::<usize>(),
            compressed in proptest::prelude::any::<bool>(),
            random in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..700),
        ) {
            let base = sample(compressed);
            let mut b = base.clone();
            for (i, v) in flips {
                let i = 128 + i % (b.len() - 128);
                b[i] ^= v;
            }
            b.truncate(128 + cut % (b.len() - 127));
            let _ = parse(&b);
            let mut r = base[..128].to_vec();
            r.extend(random);
            let _ = parse(&r);
        }
    }

    #[test]
    fn deep_nesting_and_inflation_bombs_are_refused() {
        let mut v = matrix(1, 1, vec![1.0]);
        for _ in 0..(MAX_DEPTH + 5) {
            v = Value::Cell { dims: vec![1, 1], items: vec![v] };
        }
        let e = parse(&to_bytes(&[("deep", v)], false, "MATLAB 5.0 MAT-file")).unwrap_err();
        assert!(e.0.contains("nested deeper"), "{e}");
        // 64 MB of zeros compress to about 64 kB: far past 256× the file.
        use std::io::Write;
        let mut z = flate2::write::ZlibEncoder::new(Vec::new(), flate2::Compression::best());
        z.write_all(&vec![0u8; 64 << 20]).unwrap();
        let z = z.finish().unwrap();
        let mut bomb = sample(false)[..128].to_vec();
        bomb.extend_from_slice(&MI_COMPRESSED.to_le_bytes());
        bomb.extend_from_slice(&(z.len() as u32).to_le_bytes());
        bomb.extend_from_slice(&z);
        let e = parse(&bomb).unwrap_err();
        assert!(e.0.contains("inflate past"), "{e}");
        // A cell promising 2^40 elements in a few bytes.
        let mut huge = to_bytes(&[("c", cellstr(&["a"]))], false, "MATLAB 5.0 MAT-file");
        let dims_at = huge.windows(8).position(|w| w == [1, 0, 0, 0, 1, 0, 0, 0]).unwrap();
        huge[dims_at..dims_at + 8].copy_from_slice(&[0, 0, 0, 0x40, 0, 0, 0, 0x40]);
        assert!(parse(&huge).is_err());
    }

    #[test]
    fn truncated_and_foreign_files_are_errors() {
        let bytes = to_bytes(&[("x", matrix(1, 3, vec![7.0, 8.0, 9.0]))], false, "MATLAB 5.0 MAT-file");
        assert!(parse(&bytes[..bytes.len() - 9]).is_err());
        assert!(parse(b"not a mat file").is_err());
        let mut hdf = bytes.clone();
        hdf[124] = 0;
        hdf[125] = 2;
        assert!(parse(&hdf).unwrap_err().0.contains("version"));
    }
}

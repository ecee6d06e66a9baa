//! PLY (ascii and binary little-endian) via `ply-rs-bw`, the maintained fork.
//!
//! Reads the `vertex` element's x, y, z (float or double) and, when present,
//! an intensity-like and a ring property.

use std::io::BufReader;
use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{
    Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyAccess,
    PropertyAccessResult, PropertyDef, PropertyType, ScalarType,
};
use ply_rs_bw::writer::Writer;

use super::{AXES, first_non_finite};
use crate::cloud::PointCloud;
use crate::error::{Error, Result};

const FORMAT: &str = "PLY";

/// PLY encodings placemap writes.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, clap::ValueEnum)]
pub enum PlyEncoding {
    Ascii,
    #[default]
    BinaryLittleEndian,
}

fn scalar(p: &Property) -> Option<f64> {
    Some(match *p {
        Property::Char(v) => v as f64,
        Property::UChar(v) => v as f64,
        Property::Short(v) => v as f64,
        Property::UShort(v) => v as f64,
        Property::Int(v) => v as f64,
        Property::UInt(v) => v as f64,
        Property::Float(v) => v as f64,
        Property::Double(v) => v,
        _ => return None,
    })
}

/// Reads the vertices of a PLY file.
pub fn read_ply(path: &Path) -> Result<PointCloud> {
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    read_ply_from(path, &mut BufReader::new(file), usize::MAX)
}

/// Reads PLY bytes (a request body); `name` stands in for the path in errors.
/// A header that claims more than `max_points` elements of any kind is
/// refused before the payload is read.
pub fn read_ply_bytes(name: &Path, bytes: &[u8], max_points: usize) -> Result<PointCloud> {
    read_ply_from(name, &mut std::io::Cursor::new(bytes), max_points)
}

/// The properties a vertex is read for: x, y, z, then the intensity-like
/// and ring-like names, each in the order it is preferred.
const SLOTS: [&str; 9] = [
    "x",
    "y",
    "z",
    "intensity",
    "scalar_intensity",
    "reflectance",
    "reflectivity",
    "ring",
    "laser_id",
];

/// A vertex as read: only the scalars placemap uses, 80 bytes, where
/// ply-rs's `DefaultElement` keeps a map of every property by name. A
/// binary PLY of 2 M vertices (x, y, z, intensity; 32 MB) peaked at
/// 1.52 GB RSS and took 3.9 s to convert that way, 195 MB and 0.25 s
/// this way (`placemap convert`, release build).
#[derive(Clone, Copy)]
struct Vertex {
    values: [f64; SLOTS.len()],
    /// Which of `values` the file set (bit k: `SLOTS[k]`).
    set: u16,
}

impl PropertyAccess for Vertex {
    fn new() -> Self {
        Vertex {
            values: [0.0; SLOTS.len()],
            set: 0,
        }
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        match (SLOTS.iter().position(|s| *s == name), scalar(&property)) {
            (Some(k), Some(v)) => {
                self.values[k] = v;
                self.set |= 1 << k;
                PropertyAccessResult::Set
            }
            _ => PropertyAccessResult::Ignored,
        }
    }
}

impl Vertex {
    fn get(&self, k: usize) -> Option<f64> {
        (self.set & (1 << k) != 0).then_some(self.values[k])
    }
}

fn read_ply_from(
    path: &Path,
    reader: &mut impl std::io::BufRead,
    max_points: usize,
) -> Result<PointCloud> {
    let bad = |detail: String| Error::malformed(path, FORMAT, detail);
    let parser = Parser::<Vertex>::new();
    let mut reader = ply_rs_bw::parser::Reader::new(reader);
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| bad(e.to_string()))?;
    if let Some(count) = header.elements.values().map(|e| e.count).max()
        && count > max_points
    {
        return Err(super::too_many_points(count, max_points));
    }
    let Some(def) = header.elements.get("vertex") else {
        return Err(bad("no `vertex` element in the header".into()));
    };
    let has = |n: &str| def.properties.contains_key(n);
    if !(has("x") && has("y") && has("z")) {
        return Err(bad("the vertex element lacks x, y or z".into()));
    }
    let iname = (3..7).find(|&k| has(SLOTS[k]));
    let rname = (7..9).find(|&k| has(SLOTS[k]));
    let count = def.count;
    let payload = parser
        .read_payload(&mut reader, &header)
        .map_err(|e| bad(e.to_string()))?;
    let verts = payload.get("vertex").map(Vec::as_slice).unwrap_or(&[]);
    if verts.len() != count {
        return Err(bad(format!(
            "header says {count} vertices, data holds {}",
            verts.len()
        )));
    }
    let mut cloud = PointCloud {
        points: Vec::with_capacity(verts.len()),
        intensity: iname.map(|_| Vec::with_capacity(verts.len())),
        ring: rname.map(|_| Vec::with_capacity(verts.len())),
    };
    for (i, v) in verts.iter().enumerate() {
        let (Some(x), Some(y), Some(z)) = (v.get(0), v.get(1), v.get(2)) else {
            return Err(bad(format!("vertex {i}: x, y or z is not a scalar")));
        };
        cloud.points.push([x as f32, y as f32, z as f32]);
        if let (Some(k), Some(out)) = (iname, cloud.intensity.as_mut()) {
            out.push(v.get(k).unwrap_or(0.0) as f32);
        }
        if let (Some(k), Some(out)) = (rname, cloud.ring.as_mut()) {
            out.push(v.get(k).unwrap_or(0.0) as u16);
        }
    }
    if let Some((i, axis)) = first_non_finite(&cloud.points) {
        return Err(bad(format!("vertex {i} has a non-finite {}", AXES[axis])));
    }
    Ok(cloud)
}

/// Writes the cloud as a PLY `vertex` element.
pub fn write_ply(path: &Path, cloud: &PointCloud, encoding: PlyEncoding) -> Result<()> {
    let mut ply = Ply::<DefaultElement>::new();
    ply.header.encoding = match encoding {
        PlyEncoding::Ascii => Encoding::Ascii,
        PlyEncoding::BinaryLittleEndian => Encoding::BinaryLittleEndian,
    };
    let mut def = ElementDef::new("vertex".to_string());
    let float = || PropertyType::Scalar(ScalarType::Float);
    for n in ["x", "y", "z"] {
        def.properties.add(PropertyDef::new(n.to_string(), float()));
    }
    if cloud.intensity.is_some() {
        def.properties
            .add(PropertyDef::new("intensity".to_string(), float()));
    }
    if cloud.ring.is_some() {
        def.properties.add(PropertyDef::new(
            "ring".to_string(),
            PropertyType::Scalar(ScalarType::UShort),
        ));
    }
    ply.header.elements.add(def);
    let verts = cloud
        .points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let mut e = DefaultElement::new();
            e.insert("x".to_string(), Property::Float(p[0]));
            e.insert("y".to_string(), Property::Float(p[1]));
            e.insert("z".to_string(), Property::Float(p[2]));
            if let Some(v) = &cloud.intensity {
                e.insert("intensity".to_string(), Property::Float(v[i]));
            }
            if let Some(v) = &cloud.ring {
                e.insert("ring".to_string(), Property::UShort(v[i]));
            }
            e
        })
        .collect();
    ply.payload.insert("vertex".to_string(), verts);
    ply.make_consistent()
        .map_err(|e| Error::malformed(path, FORMAT, format!("writing: {e}")))?;
    let file = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    let mut out = std::io::BufWriter::new(file);
    Writer::new()
        .write_ply(&mut out, &mut ply)
        .map_err(|e| Error::io(path, e))?;
    std::io::Write::flush(&mut out).map_err(|e| Error::io(path, e))
}

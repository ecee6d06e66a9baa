//! PLY (ascii and binary little-endian) via `ply-rs-bw`, the maintained fork.
//!
//! Reads the `vertex` element's x, y, z (float or double) and, when present,
//! an intensity-like and a ring property.

use std::io::BufReader;
use std::path::Path;

use ply_rs_bw::parser::Parser;
use ply_rs_bw::ply::{
    Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyDef, PropertyType,
    ScalarType,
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

fn read_ply_from(
    path: &Path,
    reader: &mut impl std::io::BufRead,
    max_points: usize,
) -> Result<PointCloud> {
    let bad = |detail: String| Error::malformed(path, FORMAT, detail);
    let parser = Parser::<DefaultElement>::new();
    let mut reader = ply_rs_bw::parser::Reader::new(reader);
    let header = parser
        .read_header(&mut reader)
        .map_err(|e| bad(e.to_string()))?;
    if let Some(count) = header.elements.values().map(|e| e.count).max()
        && count > max_points
    {
        return Err(super::too_many_points(count, max_points));
    }
    let payload = parser
        .read_payload(&mut reader, &header)
        .map_err(|e| bad(e.to_string()))?;
    let mut ply = Ply::<DefaultElement>::new();
    ply.header = header;
    ply.payload = payload;
    let Some(def) = ply.header.elements.get("vertex") else {
        return Err(bad("no `vertex` element in the header".into()));
    };
    let has = |n: &str| def.properties.contains_key(n);
    if !(has("x") && has("y") && has("z")) {
        return Err(bad("the vertex element lacks x, y or z".into()));
    }
    let iname = [
        "intensity",
        "scalar_intensity",
        "reflectance",
        "reflectivity",
    ]
    .into_iter()
    .find(|n| has(n));
    let rname = ["ring", "laser_id"].into_iter().find(|n| has(n));
    let verts = ply.payload.get("vertex").map(Vec::as_slice).unwrap_or(&[]);
    if verts.len() != def.count {
        return Err(bad(format!(
            "header says {} vertices, data holds {}",
            def.count,
            verts.len()
        )));
    }
    let mut cloud = PointCloud {
        points: Vec::with_capacity(verts.len()),
        intensity: iname.map(|_| Vec::with_capacity(verts.len())),
        ring: rname.map(|_| Vec::with_capacity(verts.len())),
    };
    for (i, v) in verts.iter().enumerate() {
        let get = |n: &str| v.get(n).and_then(scalar);
        let (Some(x), Some(y), Some(z)) = (get("x"), get("y"), get("z")) else {
            return Err(bad(format!("vertex {i}: x, y or z is not a scalar")));
        };
        cloud.points.push([x as f32, y as f32, z as f32]);
        if let (Some(n), Some(out)) = (iname, cloud.intensity.as_mut()) {
            out.push(get(n).unwrap_or(0.0) as f32);
        }
        if let (Some(n), Some(out)) = (rname, cloud.ring.as_mut()) {
            out.push(get(n).unwrap_or(0.0) as u16);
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

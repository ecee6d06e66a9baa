//! Round trips for every point format, and a clear error for every kind of
//! malformed input.

use std::path::Path;

use placemap::io::{
    PcdData, PlyEncoding, WriteOptions, read_cloud, read_kitti_bin, read_las, read_pcd, read_ply,
    write_cloud, write_pcd,
};
use placemap::{Error, PointCloud};

fn sample(n: usize) -> PointCloud {
    PointCloud {
        points: (0..n)
            .map(|i| {
                let f = i as f32;
                [f * 0.25 - 3.0, (f * 0.7).sin() * 10.0, -1.73 + f * 0.001]
            })
            .collect(),
        intensity: Some((0..n).map(|i| (i % 100) as f32 / 100.0).collect()),
        ring: Some((0..n).map(|i| (i % 64) as u16).collect()),
    }
}

fn assert_same_xyz(a: &PointCloud, b: &PointCloud) {
    assert_eq!(a.len(), b.len());
    for (p, q) in a.points.iter().zip(&b.points) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 1e-5, "{p:?} vs {q:?}");
        }
    }
}

fn err_text(e: Error) -> String {
    e.to_string()
}

#[test]
fn kitti_bin_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("scan.bin");
    let c = sample(1000);
    write_cloud(&path, &c, WriteOptions::default()).unwrap();
    let back = read_kitti_bin(&path).unwrap();
    assert_same_xyz(&c, &back);
    assert_eq!(back.intensity, c.intensity);
    assert_eq!(back.ring, None, "KITTI .bin has no ring field");
}

#[test]
fn pcd_round_trip_all_encodings() {
    let dir = tempfile::tempdir().unwrap();
    for data in [PcdData::Ascii, PcdData::Binary, PcdData::BinaryCompressed] {
        let path = dir.path().join(format!("{data:?}.pcd"));
        let c = sample(777);
        write_cloud(
            &path,
            &c,
            WriteOptions {
                pcd: data,
                ..Default::default()
            },
        )
        .unwrap();
        let back = read_pcd(&path).unwrap();
        assert_same_xyz(&c, &back);
        assert_eq!(back.ring, c.ring, "{data:?}");
        let (a, b) = (
            c.intensity.as_ref().unwrap(),
            back.intensity.as_ref().unwrap(),
        );
        assert!(
            a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-5),
            "{data:?}"
        );
    }
}

#[test]
fn pcd_extra_fields_are_written_in_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("g.pcd");
    let c = PointCloud::from_points(vec![[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]]);
    let g = [0.25f32, 0.75];
    write_pcd(&path, &c, &[("ground_prob", &g)], PcdData::Ascii).unwrap();
    let text = std::fs::read_to_string(&path).unwrap();
    assert!(text.contains("FIELDS x y z ground_prob"), "{text}");
    assert!(text.contains("4 5 6 0.75"), "{text}");
    let wrong = write_pcd(&path, &c, &[("ground_prob", &g[..1])], PcdData::Ascii);
    assert!(matches!(wrong, Err(Error::InvalidArgument(_))));
}

#[test]
fn ply_round_trip_both_encodings() {
    let dir = tempfile::tempdir().unwrap();
    for enc in [PlyEncoding::Ascii, PlyEncoding::BinaryLittleEndian] {
        let path = dir.path().join(format!("{enc:?}.ply"));
        let c = sample(500);
        write_cloud(
            &path,
            &c,
            WriteOptions {
                ply: enc,
                ..Default::default()
            },
        )
        .unwrap();
        let back = read_ply(&path).unwrap();
        assert_same_xyz(&c, &back);
        assert_eq!(back.ring, c.ring);
    }
}

#[test]
fn las_reads_what_the_las_crate_writes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.las");
    let c = sample(300);
    {
        let mut builder = las::Builder::from((1, 2));
        builder.transforms = las::Vector {
            x: las::Transform {
                scale: 0.0001,
                offset: 0.0,
            },
            y: las::Transform {
                scale: 0.0001,
                offset: 0.0,
            },
            z: las::Transform {
                scale: 0.0001,
                offset: 0.0,
            },
        };
        let mut w = las::Writer::from_path(&path, builder.into_header().unwrap()).unwrap();
        for (p, i) in c.points.iter().zip(c.intensity.as_ref().unwrap()) {
            w.write_point(las::Point {
                x: p[0] as f64,
                y: p[1] as f64,
                z: p[2] as f64,
                intensity: (i * 65535.0) as u16,
                ..Default::default()
            })
            .unwrap();
        }
        w.close().unwrap();
    }
    let back = read_las(&path).unwrap();
    assert_eq!(back.len(), c.len());
    for (p, q) in c.points.iter().zip(&back.points) {
        for k in 0..3 {
            assert!((p[k] - q[k]).abs() < 2e-4);
        }
    }
    assert!(write_cloud(&dir.path().join("x.las"), &c, WriteOptions::default()).is_err());
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn kitti_bytes(points: &[[f32; 4]]) -> Vec<u8> {
    points
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect()
}

#[test]
fn kitti_bin_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let empty = write(d, "empty.bin", b"");
    let e = err_text(read_kitti_bin(&empty).unwrap_err());
    assert!(e.contains("empty.bin") && e.contains("empty"), "{e}");

    let mut b = kitti_bytes(&[[1.0, 2.0, 3.0, 0.5]]);
    b.extend_from_slice(&[0, 0, 0]);
    let odd = write(d, "odd.bin", &b);
    let e = err_text(read_kitti_bin(&odd).unwrap_err());
    assert!(
        e.contains("odd.bin") && e.contains("multiple of 16") && e.contains("19 bytes"),
        "{e}"
    );

    let nan = write(
        d,
        "nan.bin",
        &kitti_bytes(&[[1.0, 2.0, 3.0, 0.5], [1.0, f32::NAN, 3.0, 0.5]]),
    );
    let e = err_text(read_kitti_bin(&nan).unwrap_err());
    assert!(
        e.contains("nan.bin") && e.contains("point 1") && e.contains("y"),
        "{e}"
    );

    let inf = write(
        d,
        "inf.bin",
        &kitti_bytes(&[[f32::INFINITY, 2.0, 3.0, 0.5]]),
    );
    let e = err_text(read_kitti_bin(&inf).unwrap_err());
    assert!(e.contains("point 0") && e.contains("non-finite x"), "{e}");

    let refl = write(d, "refl.bin", &kitti_bytes(&[[1.0, 2.0, 3.0, f32::NAN]]));
    assert!(err_text(read_kitti_bin(&refl).unwrap_err()).contains("reflectance"));

    let missing = d.join("missing.bin");
    let e = read_kitti_bin(&missing).unwrap_err();
    assert!(matches!(e, Error::Io { .. }) && e.to_string().contains("missing.bin"));
}

const PCD_HEAD: &str = "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\n";

#[test]
fn pcd_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        ("garbage.pcd", b"hello world\n".to_vec(), "header"),
        (
            "no_z.pcd",
            format!(
                "{}DATA ascii\n1 2 3\n4 5 6\n7 8 9\n",
                PCD_HEAD.replace("FIELDS x y z", "FIELDS x y w")
            )
            .into_bytes(),
            "x, y and z",
        ),
        (
            "short_ascii.pcd",
            format!("{PCD_HEAD}DATA ascii\n1 2 3\n4 5 6\n").into_bytes(),
            "",
        ),
        (
            "bad_number.pcd",
            format!("{PCD_HEAD}DATA ascii\n1 2 3\n4 five 6\n7 8 9\n").into_bytes(),
            "point 1",
        ),
        (
            "inf.pcd",
            format!("{PCD_HEAD}DATA ascii\n1 2 3\n4 inf 6\n7 8 9\n").into_bytes(),
            "infinite y",
        ),
        (
            "truncated.pcd",
            {
                let mut v = format!("{PCD_HEAD}DATA binary\n").into_bytes();
                v.extend(std::iter::repeat_n(0u8, 20));
                v
            },
            "",
        ),
    ];
    for (name, bytes, needle) in cases {
        let p = write(d, name, &bytes);
        let e = read_pcd(&p).expect_err(name);
        let t = e.to_string();
        assert!(matches!(e, Error::Malformed { .. }), "{name}: {t}");
        assert!(t.contains(name) && t.contains(needle), "{name}: {t}");
    }
    // NaN is PCL's "no return": dropped, not an error
    let p = write(
        d,
        "nan.pcd",
        format!("{PCD_HEAD}DATA ascii\n1 2 3\nnan nan nan\n7 8 9\n").as_bytes(),
    );
    assert_eq!(read_pcd(&p).unwrap().len(), 2);
}

#[test]
fn ply_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let head = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n";
    let cases: Vec<(&str, String)> = vec![
        ("garbage.ply", "not a ply\n".into()),
        ("short.ply", format!("{head}1 2 3\n4 5 6\n")),
        ("word.ply", format!("{head}1 2 3\n4 x 6\n7 8 9\n")),
        ("no_z.ply", head.replace("property float z\n", "") + "1 2\n3 4\n5 6\n"),
        ("nan.ply", format!("{head}1 2 3\nnan 5 6\n7 8 9\n")),
        ("faces_only.ply", "ply\nformat ascii 1.0\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n".into()),
    ];
    for (name, text) in cases {
        let p = write(d, name, text.as_bytes());
        let e = read_ply(&p).expect_err(name);
        let t = e.to_string();
        assert!(matches!(e, Error::Malformed { .. }), "{name}: {t}");
        assert!(t.contains(name), "{name}: {t}");
    }
    let bin = head.replace("ascii", "binary_little_endian");
    let mut bytes = bin.into_bytes();
    bytes.extend(std::iter::repeat_n(0u8, 20));
    let p = write(d, "trunc_bin.ply", &bytes);
    assert!(matches!(read_ply(&p), Err(Error::Malformed { .. })));
}

#[test]
fn las_malformed() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(
        dir.path(),
        "junk.las",
        b"LASF but not really a las file at all",
    );
    let e = read_las(&p).unwrap_err();
    assert!(
        matches!(e, Error::Malformed { .. }) && e.to_string().contains("junk.las"),
        "{e}"
    );
    let p = write(dir.path(), "empty.las", b"");
    assert!(matches!(read_las(&p), Err(Error::Malformed { .. })));
}

#[test]
fn unknown_extension_is_refused() {
    let e = read_cloud(Path::new("scan.xyz")).unwrap_err();
    assert!(matches!(e, Error::Unsupported { .. }) && e.to_string().contains("scan.xyz"));
}

#[test]
fn pose_files_round_trip_and_malformed() {
    use placemap::Pose;
    use placemap::pose::{Trajectory, read_calib_tr};
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let q = nalgebra::UnitQuaternion::from_euler_angles(0.01, -0.02, 2.5);
    let t = Trajectory {
        poses: (0..5)
            .map(|i| Pose::from_parts(nalgebra::Vector3::new(i as f64, 2.0, -0.5), q))
            .collect(),
        times: Some((0..5).map(|i| 100.0 + i as f64 * 0.1).collect()),
    };
    for (name, kitti) in [("p.kitti.txt", true), ("p.tum.txt", false)] {
        let p = d.join(name);
        if kitti {
            t.write_kitti(&p).unwrap()
        } else {
            t.write_tum(&p).unwrap()
        }
        let back = Trajectory::read(&p, None).unwrap();
        assert_eq!(back.len(), 5);
        for (a, b) in t.poses.iter().zip(&back.poses) {
            assert!((a.translation() - b.translation()).norm() < 1e-6);
            assert!(a.0.rotation.angle_to(&b.0.rotation) < 1e-6);
        }
        assert_eq!(back.times.is_some(), !kitti);
    }
    let cases = [
        ("short.txt", "1 0 0 0 0 1 0 0 0 0 1\n", "neither KITTI"),
        (
            "mixed.txt",
            "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n",
            "line 2 has 11 values",
        ),
        ("word.txt", "1 0 0 0 0 1 0 0 0 x 1 0\n", "line 1, value 10"),
        ("nan.txt", "1 0 0 0 0 1 0 0 0 0 1 nan\n", "not finite"),
        ("empty.txt", "\n\n", "no poses"),
        ("zeroq.txt", "0 1 2 3 0 0 0 0\n", "zero quaternion"),
    ];
    for (name, text, needle) in cases {
        let p = write(d, name, text.as_bytes());
        let e = Trajectory::read(&p, None).unwrap_err().to_string();
        assert!(e.contains(name) && e.contains(needle), "{name}: {e}");
    }
    let p = write(d, "calib.txt", b"P0: 1 0 0 0 0 1 0 0 0 0 1 0\n");
    assert!(
        read_calib_tr(&p)
            .unwrap_err()
            .to_string()
            .contains("no `Tr:` line")
    );
    let p = write(d, "calib2.txt", b"Tr: 1 0 0\n");
    assert!(
        read_calib_tr(&p)
            .unwrap_err()
            .to_string()
            .contains("3 values")
    );
}

/// Inputs the fuzzers (`fuzz/`) found, and the header lies they pointed
/// at: each must be a Malformed error, never a panic or a huge allocation.
#[test]
fn fuzz_found_pcd_inputs_are_errors() {
    use placemap::io::{Format, read_cloud_bytes};
    let fixture =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/fuzz/pcd-count-zero.pcd");
    let bytes = std::fs::read(&fixture).unwrap();
    let e = read_cloud_bytes(Format::Pcd, &bytes, usize::MAX).unwrap_err();
    assert!(err_text(e).contains("COUNT"));

    let head = |points: u64, data: &str| {
        format!(
            "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {points}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {points}\nDATA {data}\n"
        )
        .into_bytes()
    };
    // a compressed body that claims 4 GiB uncompressed in 20 bytes
    let mut lie = head(357_913_941, "binary_compressed");
    lie.extend(12u32.to_le_bytes());
    lie.extend(u32::MAX.to_le_bytes());
    lie.extend([0u8; 12]);
    let e = err_text(read_cloud_bytes(Format::Pcd, &lie, usize::MAX).unwrap_err());
    assert!(
        e.contains("uncompressed") || e.contains("cannot hold"),
        "{e}"
    );
    // sizes that agree with POINTS but not with the compressed length
    let mut lie = head(1_000_000, "binary_compressed");
    lie.extend(12u32.to_le_bytes());
    lie.extend(12_000_000u32.to_le_bytes());
    lie.extend([0u8; 12]);
    let e = err_text(read_cloud_bytes(Format::Pcd, &lie, usize::MAX).unwrap_err());
    assert!(e.contains("cannot hold"), "{e}");
    // binary data shorter than POINTS records
    let mut lie = head(1_000_000_000, "binary");
    lie.extend([0u8; 24]);
    let e = err_text(read_cloud_bytes(Format::Pcd, &lie, usize::MAX).unwrap_err());
    assert!(e.contains("need"), "{e}");
    // text that cannot hold its points
    let mut lie = head(1_000_000_000, "ascii");
    lie.extend(b"1 2 3\n");
    let e = err_text(read_cloud_bytes(Format::Pcd, &lie, usize::MAX).unwrap_err());
    assert!(e.contains("cannot fit"), "{e}");
    // WIDTH × HEIGHT against POINTS
    let mut lie = head(10, "binary");
    lie = String::from_utf8(lie)
        .unwrap()
        .replace("POINTS 10", "POINTS 11")
        .into_bytes();
    lie.extend([0u8; 132]);
    let e = err_text(read_cloud_bytes(Format::Pcd, &lie, usize::MAX).unwrap_err());
    assert!(e.contains("WIDTH"), "{e}");
    // and a good compressed file still reads
    let dir = tempfile::tempdir().unwrap();
    let cloud = sample(100);
    let path = dir.path().join("ok.pcd");
    placemap::io::write_cloud(
        &path,
        &cloud,
        placemap::io::WriteOptions {
            pcd: placemap::io::PcdData::BinaryCompressed,
            ..Default::default()
        },
    )
    .unwrap();
    let back = read_cloud_bytes(Format::Pcd, &std::fs::read(&path).unwrap(), usize::MAX).unwrap();
    assert_same_xyz(&cloud, &back);
}

/// A request body's reader takes the server's point limit and checks it
/// against what the header claims, before it allocates; a file from disk
/// has none. A PLY with faces, lists and an intensity still reads.
#[test]
fn request_bodies_are_read_within_the_point_limit() {
    use placemap::io::{Format, read_cloud_bytes};
    let over = |e: Error| {
        let t = err_text(e);
        assert!(t.contains("at most 1000"), "{t}");
    };
    // KITTI: 1001 points of 16 bytes
    over(read_cloud_bytes(Format::KittiBin, &vec![0u8; 16 * 1001], 1000).unwrap_err());
    assert_eq!(
        read_cloud_bytes(Format::KittiBin, &vec![0u8; 16 * 1000], 1000)
            .unwrap()
            .len(),
        1000
    );
    // PCD, each encoding, claiming a billion points in a few bytes
    let head = |data: &str| {
        format!(
            "VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1000000000\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 1000000000\nDATA {data}\n1 2 3\n"
        )
        .into_bytes()
    };
    for data in ["ascii", "binary", "binary_compressed"] {
        over(read_cloud_bytes(Format::Pcd, &head(data), 1000).unwrap_err());
    }
    // binary_compressed that unpacks past 64 bytes a permitted point
    let mut big = b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 100\nWIDTH 900\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 900\nDATA binary_compressed\n".to_vec();
    let unpacked = 900u32 * (4 + 4 + 400);
    big.extend(4000u32.to_le_bytes());
    big.extend(unpacked.to_le_bytes());
    big.extend(vec![0u8; 4000]);
    let t = err_text(read_cloud_bytes(Format::Pcd, &big, 1000).unwrap_err());
    assert!(t.contains("binary_compressed data of"), "{t}");
    // PLY: a vertex count, and any element's, over the limit
    let ply = |n: usize| {
        format!(
            "ply\nformat ascii 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar intensity\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n{}3 0 1 2\n",
            (0..n.min(3)).map(|i| format!("{i} 1 2 {}\n", 10 * i)).collect::<String>()
        )
        .into_bytes()
    };
    over(read_cloud_bytes(Format::Ply, &ply(1_000_000_000), 1000).unwrap_err());
    let cloud = read_cloud_bytes(Format::Ply, &ply(3), 1000).unwrap();
    assert_eq!(
        cloud.points,
        vec![[0.0, 1.0, 2.0], [1.0, 1.0, 2.0], [2.0, 1.0, 2.0]]
    );
    assert_eq!(cloud.intensity, Some(vec![0.0, 10.0, 20.0]));
}

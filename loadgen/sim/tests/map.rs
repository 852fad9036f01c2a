//! Map loading: YAML keys, image formats, pixel rules, row order, errors, and the
//! real BARN development maps.

use hybridnav_sim::Point;
use hybridnav_sim::map::{Cell, GrayImage, MapError, MapMeta, MapMode, OccupancyGrid, StartGoal};
use hybridnav_sim::metrics::reference_path;
use hybridnav_sim::robot::BODY_RADIUS_M;
use std::path::{Path, PathBuf};

fn pgm_p5(width: usize, height: usize, pixels: &[u8]) -> Vec<u8> {
    assert_eq!(pixels.len(), width * height);
    let mut v = format!("P5\n# made by a test\n{width} {height}\n255\n").into_bytes();
    v.extend_from_slice(pixels);
    v
}

fn yaml(image: &str, negate: u8, extra: &str) -> String {
    format!(
        "image: {image}\nresolution: 0.5\norigin: [1.0, 2.0, 0.0]\nnegate: {negate}\noccupied_thresh: 0.65\nfree_thresh: 0.196\n{extra}"
    )
}

fn write_map(dir: &Path, name: &str, yaml_text: &str, image_name: &str, image: &[u8]) -> PathBuf {
    std::fs::write(dir.join(image_name), image).unwrap();
    let path = dir.join(format!("{name}.yaml"));
    std::fs::write(&path, yaml_text).unwrap();
    path
}

/// 4 × 3 image, row 0 at the top:
/// ```text
/// row 0:   0 254 254 254     (black top-left)
/// row 1: 254 254 254 254
/// row 2: 254 254 254   0     (black bottom-right)
/// ```
const IMG: [u8; 12] = [0, 254, 254, 254, 254, 254, 254, 254, 254, 254, 254, 0];

#[test]
fn origin_resolution_and_row_order() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_map(dir.path(), "m", &yaml("m.pgm", 0, ""), "m.pgm", &pgm_p5(4, 3, &IMG));
    let g = OccupancyGrid::load(&path).unwrap();
    assert_eq!((g.width(), g.height(), g.resolution()), (4, 3, 0.5));
    assert_eq!((g.width_m(), g.height_m()), (2.0, 1.5));
    let b = g.bounds();
    assert_eq!((b.min, b.max), (Point::new(1.0, 2.0), Point::new(3.0, 3.5)));
    // Image row 0 is the top: the top-left pixel is the cell at the highest y.
    assert!(g.is_occupied(1.1, 3.4));
    assert!(!g.is_occupied(1.1, 2.1));
    // The bottom-right pixel is the cell at the lowest y, highest x.
    assert!(g.is_occupied(2.9, 2.1));
    assert!(!g.is_occupied(2.9, 3.4));
    assert_eq!(g.cell(0, 2), Some(Cell::Occupied));
    assert_eq!(g.cell(3, 0), Some(Cell::Occupied));
    assert_eq!(g.cell(0, 0), Some(Cell::Free));
    assert_eq!(g.occupied_count(), 2);
    // Outside the map is occupied.
    assert!(g.is_occupied(0.99, 2.5));
    assert!(g.is_occupied(2.0, 3.51));
    assert!(g.is_occupied(f64::NAN, 2.5));
    assert_eq!(g.cell(-1, 0), None);
}

#[test]
fn negate_inverts() {
    let dir = tempfile::tempdir().unwrap();
    let path = write_map(dir.path(), "m", &yaml("m.pgm", 1, ""), "m.pgm", &pgm_p5(4, 3, &IMG));
    let g = OccupancyGrid::load(&path).unwrap();
    // 254/255 = 0.996 > 0.65: the white pixels are occupied now; black is free.
    assert_eq!(g.occupied_count(), 10);
    assert_eq!(g.cell(0, 2), Some(Cell::Free));
    assert!(!g.is_occupied(1.1, 3.4));
    // negate may be written as a boolean too.
    let meta = MapMeta::from_yaml_str(&yaml("m.pgm", 0, "").replace("negate: 0", "negate: true")).unwrap();
    assert!(meta.negate);
}

#[test]
fn thresholds_are_strict_on_the_right_side() {
    let meta = MapMeta::from_yaml_str(&yaml("x.pgm", 0, "")).unwrap();
    assert_eq!(meta.mode, MapMode::Trinary);
    // p = (255 − v)/255 > 0.65 ⇔ v < 89.25; p < 0.196 ⇔ v > 205.02.
    assert_eq!(meta.classify(89, None), Cell::Occupied); // p = 0.6510
    assert_eq!(meta.classify(90, None), Cell::Unknown); // p = 0.6471
    assert_eq!(meta.classify(205, None), Cell::Unknown); // p = 0.19608
    assert_eq!(meta.classify(206, None), Cell::Free); // p = 0.19216
    // Exactly at the threshold is not occupied: p > thresh.
    let at = MapMeta::from_yaml_str(&yaml("x.pgm", 0, "").replace("0.65", "0.6")).unwrap();
    assert_eq!(at.classify(102, None), Cell::Unknown); // p = 153/255 = 0.6 exactly
    assert_eq!(at.classify(101, None), Cell::Occupied);
    // Negated: p = v/255.
    let neg = MapMeta::from_yaml_str(&yaml("x.pgm", 1, "")).unwrap();
    assert_eq!(neg.classify(166, None), Cell::Occupied); // 0.651
    assert_eq!(neg.classify(49, None), Cell::Free); // 0.192
    // Unknown cells are free space for the simulator.
    let img = GrayImage { width: 1, height: 1, gray: vec![150], alpha: None };
    let g = OccupancyGrid::from_image(&meta, &img).unwrap();
    assert_eq!(g.cell(0, 0), Some(Cell::Unknown));
    assert!(!g.is_occupied(1.1, 2.1));
}

#[test]
fn scale_and_raw_modes() {
    let scale = MapMeta::from_yaml_str(&yaml("x.png", 0, "mode: scale\n")).unwrap();
    assert_eq!(scale.mode, MapMode::Scale);
    assert_eq!(scale.classify(0, Some(255)), Cell::Occupied);
    assert_eq!(scale.classify(0, Some(254)), Cell::Unknown);
    let trinary = MapMeta::from_yaml_str(&yaml("x.png", 0, "mode: trinary\n")).unwrap();
    assert_eq!(trinary.classify(0, Some(0)), Cell::Occupied, "trinary ignores alpha");
    let raw = MapMeta::from_yaml_str(&yaml("x.pgm", 0, "mode: raw\n")).unwrap();
    assert_eq!(raw.classify(100, None), Cell::Occupied);
    assert_eq!(raw.classify(0, None), Cell::Free);
    assert_eq!(raw.classify(50, None), Cell::Unknown);
    assert_eq!(raw.classify(101, None), Cell::Unknown);
    assert_eq!(raw.classify(255, None), Cell::Unknown);
}

#[test]
fn pgm_variants() {
    // P2 with comments, maxval 15 (scaled to 255).
    let p2 = b"P2\n# comment\n3 2 # trailing\n15\n0 15 7\n# inside\n15 15 0\n";
    let img = GrayImage::decode(p2).unwrap();
    assert_eq!((img.width, img.height), (3, 2));
    assert_eq!(img.gray, vec![0, 255, 119, 255, 255, 0]);
    // 16-bit P5, big-endian.
    let mut p5 = b"P5 2 1 65535\n".to_vec();
    p5.extend_from_slice(&[0x00, 0x00, 0xff, 0xff]);
    assert_eq!(GrayImage::decode(&p5).unwrap().gray, vec![0, 255]);
    // Errors.
    for (bad, what) in [
        (&b"P5\n4 3\n255\n\x00\x01"[..], "raster shorter"),
        (&b"P5\n4 x 255\n"[..], "height"),
        (&b"P5\n0 3\n255\n"[..], "empty"),
        (&b"P5\n1 1\n0\n\x00"[..], "maxval"),
        (&b"P5\n1 1\n70000\n\x00"[..], "maxval"),
        (&b"P2\n2 1\n10\n3 11\n"[..], "exceeds maxval"),
        (&b"P2\n2 1\n10\n3\n"[..], "only 1 of 2"),
        (&b"P5\n99999 99999\n255\n"[..], "accepted"),
        (&b"GIF89a"[..], "not a PGM"),
    ] {
        let e = GrayImage::decode(bad).unwrap_err().to_string();
        assert!(e.contains(what), "{e:?} should mention {what:?}");
    }
}

fn png_bytes(width: u32, height: u32, color: png::ColorType, data: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(color);
        enc.set_depth(png::BitDepth::Eight);
        let mut w = enc.write_header().unwrap();
        w.write_image_data(data).unwrap();
    }
    out
}

#[test]
fn png_gray_rgb_and_alpha() {
    let dir = tempfile::tempdir().unwrap();
    let gray = png_bytes(4, 3, png::ColorType::Grayscale, &IMG);
    let path = write_map(dir.path(), "g", &yaml("g.png", 0, ""), "g.png", &gray);
    let g = OccupancyGrid::load(&path).unwrap();
    let reference =
        OccupancyGrid::load(&write_map(dir.path(), "p", &yaml("p.pgm", 0, ""), "p.pgm", &pgm_p5(4, 3, &IMG))).unwrap();
    assert_eq!(g, reference, "a PNG and a PGM of the same pixels give the same grid");

    // RGB: the mean of the channels. (0, 0, 30) → 10 → occupied; (255, 255, 200) → 237 → free.
    let rgb = png_bytes(2, 1, png::ColorType::Rgb, &[0, 0, 30, 255, 255, 200]);
    let img = GrayImage::decode(&rgb).unwrap();
    assert_eq!(img.gray, vec![10, 237]);
    assert!(img.alpha.is_none());

    // RGBA in scale mode: the transparent pixel is unknown.
    let rgba = png_bytes(2, 1, png::ColorType::Rgba, &[0, 0, 0, 255, 0, 0, 0, 100]);
    let path = write_map(dir.path(), "a", &yaml("a.png", 0, "mode: scale\n"), "a.png", &rgba);
    let g = OccupancyGrid::load(&path).unwrap();
    assert_eq!(g.cell(0, 0), Some(Cell::Occupied));
    assert_eq!(g.cell(1, 0), Some(Cell::Unknown));

    // A truncated PNG is an error, not a panic.
    let e = GrayImage::decode(&gray[..gray.len() / 2]).unwrap_err();
    assert!(matches!(e, MapError::Png(_)), "{e}");
}

#[test]
fn yaml_errors_are_clear() {
    let ok = yaml("m.pgm", 0, "");
    for (text, what) in [
        ("image: [unclosed\n".to_string(), "map YAML"),
        (ok.replace("resolution: 0.5\n", ""), "resolution"),
        (ok.clone() + "Mode: scale\n", "Mode"),
        (ok.replace("resolution: 0.5", "resolution: -1"), "resolution"),
        (ok.replace("resolution: 0.5", "resolution: fast"), "resolution"),
        (ok.replace("[1.0, 2.0, 0.0]", "[1.0, 2.0]"), "origin"),
        (ok.replace("[1.0, 2.0, 0.0]", "[1.0, 2.0, 0.5]"), "yaw"),
        (ok.replace("negate: 0", "negate: 2"), "negate"),
        (ok.replace("negate: 0", "negate: maybe"), "negate"),
        (ok.replace("0.65", "1.5"), "occupied_thresh"),
        (ok.replace("0.196", "0.7"), "free_thresh"),
        (ok.clone() + "mode: fancy\n", "mode"),
        (ok.replace("image: m.pgm", "image: ''"), "image"),
        (String::new(), "map YAML"),
    ] {
        let e = MapMeta::from_yaml_str(&text).unwrap_err().to_string();
        assert!(e.contains(what), "{e:?} should mention {what:?} for {text:?}");
    }
    // Integers where floats are expected, quoted strings, block sequences, comments.
    let relaxed = "# a map\nimage: \"m.pgm\"\nresolution: 1\norigin:\n  - -3\n  - 2.5\n  - 0\nnegate: 0\noccupied_thresh: 0.65\nfree_thresh: 0.196\n";
    let meta = MapMeta::from_yaml_str(relaxed).unwrap();
    assert_eq!((meta.resolution, meta.origin), (1.0, Point::new(-3.0, 2.5)));
}

#[test]
fn missing_files_name_the_path() {
    let dir = tempfile::tempdir().unwrap();
    let missing_yaml = dir.path().join("nope.yaml");
    let e = OccupancyGrid::load(&missing_yaml).unwrap_err().to_string();
    assert!(e.contains("nope.yaml") && e.contains("cannot read"), "{e}");
    let path = dir.path().join("m.yaml");
    std::fs::write(&path, yaml("absent.pgm", 0, "")).unwrap();
    let e = OccupancyGrid::load(&path).unwrap_err().to_string();
    assert!(e.contains("absent.pgm") && e.contains("cannot read"), "{e}");
    // A broken image names the image file.
    std::fs::write(dir.path().join("absent.pgm"), b"P5\n4 3\n255\n").unwrap();
    let e = OccupancyGrid::load(&path).unwrap_err().to_string();
    assert!(e.contains("absent.pgm") && e.contains("PGM"), "{e}");
    // An absolute image path is used as is.
    let abs = dir.path().join("abs.pgm");
    std::fs::write(&abs, pgm_p5(4, 3, &IMG)).unwrap();
    let other = tempfile::tempdir().unwrap();
    let p = other.path().join("m.yaml");
    std::fs::write(&p, yaml(&abs.display().to_string(), 0, "")).unwrap();
    assert_eq!(OccupancyGrid::load(&p).unwrap().occupied_count(), 2);
}

#[test]
fn ascii_and_cells_constructors() {
    let g = OccupancyGrid::from_ascii(&["#..", ".?."], 1.0, Point::new(0.0, 0.0)).unwrap();
    assert_eq!(g.cell(0, 1), Some(Cell::Occupied));
    assert_eq!(g.cell(1, 0), Some(Cell::Unknown));
    assert!(OccupancyGrid::from_ascii(&["#..", ".."], 1.0, Point::default()).is_err());
    assert!(OccupancyGrid::from_ascii(&["#x."], 1.0, Point::default()).is_err());
    assert!(OccupancyGrid::from_cells(2, 2, 1.0, Point::default(), vec![Cell::Free; 3]).is_err());
    assert!(OccupancyGrid::from_cells(1, 1, 0.0, Point::default(), vec![Cell::Free]).is_err());
}

#[test]
fn start_goal_lines() {
    let sg = StartGoal::parse("--start=-2.25,3.0,1.5708 --goal=-2.25,13.0\n").unwrap();
    assert_eq!(sg.start.position(), Point::new(-2.25, 3.0));
    assert_eq!(sg.start.theta.to_string(), "1.5708", "the heading as written");
    assert_eq!(sg.goal, Point::new(-2.25, 13.0));
    assert_eq!(StartGoal::parse("--goal=1,2 --start=0,0,0").unwrap().goal, Point::new(1.0, 2.0));
    for (bad, what) in [
        ("--start=1,2 --goal=1,2", "3 comma-separated"),
        ("--start=1,2,3", "no --goal"),
        ("--goal=1,2", "no --start"),
        ("--start=1,2,3 --goal=1,x", "not a finite number"),
        ("--start=1,2,3 --goal=1,2 --goal=3,4", "twice"),
        ("--start=1,2,3 --goal=1,2 --speed=3", "unexpected"),
        ("--start=1,2,inf --goal=1,2", "finite"),
    ] {
        let e = StartGoal::parse(bad).unwrap_err().to_string();
        assert!(e.contains(what), "{e:?} should mention {what:?}");
    }
}

fn barn_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../maps/barn-dev")
}

const BARN: [u32; 10] = [1, 31, 61, 91, 121, 151, 181, 211, 241, 271];

#[test]
fn barn_dev_maps_load() {
    for n in BARN {
        let dir = barn_dir();
        let g = OccupancyGrid::load(&dir.join(format!("barn_{n}.yaml"))).unwrap();
        assert_eq!((g.width(), g.height(), g.resolution()), (90, 240, 0.05), "barn_{n}");
        let b = g.bounds();
        assert!((b.min.x + 4.5).abs() < 1e-9 && (b.min.y - 2.0).abs() < 1e-9, "barn_{n}: {b:?}");
        assert!(b.max.x.abs() < 1e-9 && (b.max.y - 14.0).abs() < 1e-9, "barn_{n}: {b:?}");
        let sg = StartGoal::load(&dir.join(format!("barn_{n}.start_goal"))).unwrap();
        assert_eq!(sg.start.position(), Point::new(-2.25, 3.0));
        assert_eq!(sg.goal, Point::new(-2.25, 13.0));
        assert!((sg.start.theta - core::f64::consts::FRAC_PI_2).abs() < 1e-4);
        // Start and goal are in free space; the left wall (first two columns) is
        // occupied along the whole map.
        assert!(!g.is_occupied(sg.start.x, sg.start.y) && !g.is_occupied(sg.goal.x, sg.goal.y));
        for k in 0..240 {
            assert!(g.is_occupied(-4.49, 2.0 + 0.05 * f64::from(k) + 0.025), "barn_{n}: left wall at row {k}");
        }
        // The obstacle field lies between start and goal: the open bands near the
        // start (y ≈ 3) and the goal (y ≈ 13) are free across the middle.
        for x in [-3.5, -2.25, -1.0] {
            assert!(!g.is_occupied(x, 3.0) && !g.is_occupied(x, 13.0), "barn_{n} at x = {x}");
        }
        let path = reference_path(&g, sg.start.position(), sg.goal, BODY_RADIUS_M).unwrap();
        assert!(path.length_m >= 10.0 - 1e-9 && path.length_m < 14.0, "barn_{n}: {}", path.length_m);
    }
}

/// The development maps in the repository are the shared ones, cell for cell.
/// The shared copy sits beside the checkout (`../shared/maps/barn-dev`); where
/// it is absent the test says so and passes, unless `HYBRIDNAV_REQUIRE_SHARED=1`
/// demands it (then a missing copy fails).
#[test]
fn barn_in_repo_copy_matches_shared() {
    let shared = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../../shared/maps/barn-dev");
    if !shared.exists() {
        let required = std::env::var("HYBRIDNAV_REQUIRE_SHARED").is_ok_and(|v| v == "1");
        assert!(!required, "{} missing and HYBRIDNAV_REQUIRE_SHARED=1", shared.display());
        eprintln!("SKIPPED: {} absent, nothing to compare against", shared.display());
        return;
    }
    for n in BARN {
        let name = format!("barn_{n}.yaml");
        let a = OccupancyGrid::load(&barn_dir().join(&name)).unwrap();
        let b = OccupancyGrid::load(&shared.join(&name)).unwrap();
        assert_eq!(a, b, "{name}");
    }
}

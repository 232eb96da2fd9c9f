//! The `atlasmorph` binary as a process: each subcommand's exit code and output, bad input → exit
//! code 2 and one line on stderr, and the known answers of `demo` and `register` through the mesh
//! files they write.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Mutex;

use atlasmorph::demo::{demo_atlas, demo_subject, demo_truth};
use atlasmorph::io::mesh_formats::{read_mesh, write_mesh, ReadOptions};
use serde_json::Value;

/// Mean node error (mm) of `demo`'s written mesh against the known deformation; measured 0.518
/// (0.629 before outlier weighting, line sweeps and refinement; the bounds here leave 10–15 % for
/// other compilers and processors).
const DEMO_MEAN_NODE_ERROR_MM: f64 = 0.60;
/// Largest node error (mm) of the same; measured 2.271 (2.311 before).
const DEMO_MAX_NODE_ERROR_MM: f64 = 2.6;
/// Mean node error (mm) of `register` with two quick FFD levels of two cycles (and each level's
/// continuous refinement) on the demo inputs; measured 0.704 (largest 2.163); 0.897 (2.586) without
/// the refinement.
const QUICK_MEAN_NODE_ERROR_MM: f64 = 0.8;
/// Largest node difference (mm) between `--mesh-frame ras` on the RAS copy of the atlas mesh and
/// the LPS run; measured 0 (the same registration, nodes written to the same digits).
const RAS_VS_LPS_MM: f64 = 1e-6;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
}

fn run(args: &[&str]) -> Output {
    bin().args(args).stdin(Stdio::null()).output().expect("run atlasmorph")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Exit code 0; the stdout.
fn ok(args: &[&str]) -> String {
    let o = run(args);
    assert_eq!(o.status.code(), Some(0), "{args:?}: {}", String::from_utf8_lossy(&o.stderr));
    stdout(&o)
}

/// Exit code 2, nothing on stdout and one line on stderr, `atlasmorph: …` containing `want`.
fn bad(args: &[&str], want: &str) {
    let o = run(args);
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(2), "{args:?}: {err}");
    assert_eq!(err.lines().count(), 1, "{args:?}: not one line: {err:?}");
    assert!(err.starts_with("atlasmorph: ") && err.ends_with('\n'), "{args:?}: {err:?}");
    assert!(err.contains(want), "{args:?}: {err:?} lacks {want:?}");
    assert!(o.stdout.is_empty(), "{args:?}: stdout {:?}", stdout(&o));
}

fn tmp(name: &str) -> PathBuf {
    let d = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli").join(format!(
        "{name}-{}",
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos()
    ));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// The demo inputs, written once by `demo --inputs-only`.
fn inputs() -> PathBuf {
    static LOCK: Mutex<()> = Mutex::new(());
    let _g = LOCK.lock().unwrap_or_else(|e| e.into_inner());
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join("cli-demo-inputs");
    if !dir.join("atlas_mesh.vtk").exists() {
        let out = ok(&["demo", "--inputs-only", "--out", s(&dir)]);
        assert_eq!(out, format!("demo inputs written to {}\n", dir.display()));
    }
    dir
}

/// (mean, max) distance (mm) of `mesh`'s nodes from the atlas mesh nodes moved by the demo truth.
fn node_error(mesh: &Path) -> (f64, f64) {
    let atlas = demo_atlas().unwrap();
    let truth = demo_truth(&atlas);
    let m = read_mesh(mesh, &ReadOptions::default()).unwrap();
    assert_eq!(m.points.len(), atlas.mesh.points.len());
    assert_eq!(m.cells, atlas.mesh.cells, "the morph changed the connectivity");
    let d: Vec<f64> = atlas
        .mesh
        .points
        .iter()
        .zip(&m.points)
        .map(|(y, p)| {
            let t = truth.apply(*y);
            ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt()
        })
        .collect();
    (d.iter().sum::<f64>() / d.len() as f64, d.iter().copied().fold(0.0, f64::max))
}

fn max_node_difference(a: &Path, b: &Path) -> f64 {
    let (a, b) =
        (read_mesh(a, &ReadOptions::default()).unwrap(), read_mesh(b, &ReadOptions::default()).unwrap());
    assert_eq!(a.cells, b.cells);
    a.points
        .iter()
        .zip(&b.points)
        .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn usage_errors_are_one_line_and_help_is_not_an_error() {
    bad(&[], "a subcommand is required");
    bad(&["frobnicate"], "unrecognized subcommand 'frobnicate'");
    bad(&["register", "--bogus"], "see 'atlasmorph register --help'");
    bad(&["register", "--out", "x"], "--atlas-image");
    bad(&["inspect"], "required");
    bad(&["serve", "--workers", "many"], "invalid value 'many'");
    let help = ok(&["register", "--help"]);
    assert!(help.contains("--mesh-frame"), "{help}");
    assert_eq!(ok(&["--version"]), format!("atlasmorph {}\n", env!("CARGO_PKG_VERSION")));
}

#[test]
fn openapi_prints_the_served_document() {
    let out = ok(&["openapi"]);
    let doc: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(doc, serde_json::from_str::<Value>(&atlasmorph::service::openapi::document_json()).unwrap());
    assert!(doc["openapi"].as_str().unwrap().starts_with("3."), "{}", doc["openapi"]);
    for path in ["/v1/jobs", "/v1/jobs/{id}/mesh", "/v1/volumes", "/v1/atlases"] {
        assert!(doc["paths"][path].is_object(), "{path} missing");
    }
    // Volumes are uploaded, read and deleted one by one; there is no list.
    assert!(doc["paths"]["/v1/volumes"]["get"].is_null());
}

#[test]
#[cfg(unix)]
fn output_to_a_closed_pipe_ends_quietly() {
    use std::os::unix::process::ExitStatusExt;
    use std::process::Stdio;
    // More than a Linux pipe holds (64 KiB), so the command writes into a pipe nobody reads.
    assert!(atlasmorph::service::openapi::document_json().len() > 65_536);
    let mut child = bin().arg("openapi").stdout(Stdio::piped()).stderr(Stdio::piped()).spawn().unwrap();
    drop(child.stdout.take());
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!stderr.contains("panicked"), "{stderr}");
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{:?} {stderr}", out.status);
}

#[test]
fn print_config_layers_file_environment_and_flags() {
    let dir = tmp("config");
    let file = dir.join("c.toml");
    std::fs::write(&file, "workers = 3\nmax_attempts = 5\ncallback_secret = \"hush\"\n").unwrap();
    let o = bin()
        .args(["serve", "--print-config", "--workers", "2", "--config", s(&file)])
        .env("ATLASMORPH_MAX_ATTEMPTS", "4")
        .env("ATLASMORPH_LEASE_SECONDS", "9")
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0), "{}", String::from_utf8_lossy(&o.stderr));
    let c: toml::Table = stdout(&o).parse().unwrap();
    assert_eq!(c["workers"].as_integer(), Some(2), "flag over file");
    assert_eq!(c["max_attempts"].as_integer(), Some(4), "environment over file");
    assert_eq!(c["lease_seconds"].as_integer(), Some(9), "environment over default");
    assert_eq!(c["job_timeout_seconds"].as_integer(), Some(3600), "default");
    assert_eq!(c["callback_secret"].as_str(), Some("(set)"), "the secret is not printed");
    assert!(!stdout(&o).contains("hush"));
    // `worker` resolves the same way.
    let o = bin().args(["worker", "--print-config", "--config", s(&file)]).output().unwrap();
    assert_eq!(o.status.code(), Some(0));
    let c: toml::Table = stdout(&o).parse().unwrap();
    assert_eq!((c["workers"].as_integer(), c["max_attempts"].as_integer()), (Some(3), Some(5)));

    let o = bin().args(["serve", "--print-config"]).env("ATLASMORPH_LEASE_SECONDS", "1").output().unwrap();
    assert_eq!(o.status.code(), Some(2));
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(err, "atlasmorph: lease_seconds must be at least 2\n");
    std::fs::write(&file, "wrkers = 3\n").unwrap();
    bad(&["serve", "--print-config", "--config", s(&file)], "unknown key 'wrkers'");
    bad(&["worker", "--print-config", "--config", s(&dir.join("missing.toml"))], "missing.toml");
    bad(&["token", "create", "--tenant", "*", "--data-dir", s(&dir)], "--tenant must be");
}

#[test]
fn inspect_quality_convert_repair_and_overlap_on_the_demo_inputs() {
    let dir = inputs();
    let out = tmp("tools");
    let atlas = demo_atlas().unwrap();
    let truth = demo_truth(&atlas);
    let (subject, _) = demo_subject(&atlas, &truth);

    // inspect: the geometry of the written subject.
    let v: Value = serde_json::from_str(&ok(&["inspect", "--json", s(&dir.join("subject.nii.gz"))])).unwrap();
    let g = &subject.geometry;
    assert_eq!(v["shape"], serde_json::json!(g.shape), "{v}");
    for a in 0..3 {
        assert!((v["spacing"][a].as_f64().unwrap() - g.spacing[a]).abs() < 1e-6, "{v}");
        assert!((v["origin_lps"][a].as_f64().unwrap() - g.origin[a]).abs() < 1e-4, "{v}");
    }
    assert_eq!(v["source"], "nifti");
    let text = ok(&["inspect", s(&dir.join("subject.nii.gz"))]);
    assert!(text.starts_with(&format!("{}\n", dir.join("subject.nii.gz").display())), "{text}");
    bad(&["inspect", s(&dir.join("nothing.nii.gz"))], "nothing.nii.gz");

    // quality: the atlas mesh is 740 regular hexahedra.
    let q: Value = serde_json::from_str(&ok(&["quality", "--json", s(&dir.join("atlas_mesh.vtk"))])).unwrap();
    assert_eq!(
        (q["elements"]["total"].as_u64(), q["elements"]["hexahedron"].as_u64()),
        (Some(740), Some(740))
    );
    assert_eq!(q["irregular"], 0, "{q}");
    bad(&["quality", s(&dir.join("subject.nii.gz"))], "subject.nii.gz");

    // convert: to Gmsh and back, the same nodes and cells.
    let msh = out.join("atlas.msh");
    let line = ok(&["convert", s(&dir.join("atlas_mesh.vtk")), s(&msh)]);
    assert!(line.contains("atlas.msh"), "{line}");
    assert!(max_node_difference(&msh, &dir.join("atlas_mesh.vtk")) < 1e-9);
    bad(&["convert", s(&dir.join("atlas_mesh.vtk")), s(&out.join("atlas.xyz"))], "xyz");
    bad(&["convert", s(&dir.join("atlas_mesh.vtk")), s(&msh), "--ansys-scale", "0"], "--ansys-scale");

    // repair: the atlas has no irregular element but two corner angles > 179.9° (paper Table 2
    // errors); on its own they are mended by small moves of a few nodes...
    let atlas_mesh = dir.join("atlas_mesh.vtk");
    let fixed = out.join("repaired.vtk");
    let r: Value = serde_json::from_str(&ok(&["repair", "--json", s(&atlas_mesh), s(&fixed)])).unwrap();
    assert_eq!((r["irregular_before"].as_u64(), r["irregular_after"].as_u64()), (Some(0), Some(0)), "{r}");
    assert_eq!(
        (r["corner_angle_errors_before"].as_u64(), r["corner_angle_errors_after"].as_u64()),
        (Some(2), Some(0)),
        "{r}"
    );
    let moved = max_node_difference(&fixed, &atlas_mesh);
    assert!(moved > 0.0 && moved <= r["max_move_mm"].as_f64().unwrap() + 1e-9 && moved < 0.5, "{moved} {r}");
    // ...and against itself as the atlas, its own errors are left alone: nothing moves.
    let same = out.join("repaired-vs-atlas.vtk");
    let r: Value =
        serde_json::from_str(&ok(&["repair", "--json", s(&atlas_mesh), s(&same), "--atlas", s(&atlas_mesh)]))
            .unwrap();
    assert_eq!(r["nodes_moved"].as_u64(), Some(0), "{r}");
    assert_eq!(max_node_difference(&same, &atlas_mesh), 0.0);

    // overlap: a mask with itself; its volume is its voxel count times the voxel volume.
    let mask = dir.join("atlas_mask.nii.gz");
    let o: Value = serde_json::from_str(&ok(&["overlap", "--json", s(&mask), s(&mask)])).unwrap();
    let voxels = atlas.mask.as_slice().iter().filter(|v| **v > 0.5).count() as f64;
    let sp = atlas.mask.geometry.spacing;
    assert_eq!((o["dice"].as_f64(), o["hausdorff_mm"].as_f64()), (Some(1.0), Some(0.0)), "{o}");
    assert!((o["volume_a_mm3"].as_f64().unwrap() - voxels * sp[0] * sp[1] * sp[2]).abs() < 1e-6, "{o}");
    bad(&["overlap", s(&mask), s(&dir.join("subject_mask.nii.gz"))], "grid");
}

#[test]
fn demo_morphs_the_mesh_to_the_known_answer() {
    let out = tmp("demo");
    let text = ok(&["demo", "--threads", "2", "--out", s(&out)]);
    for f in ["mesh.vtk", "registration.json", "quality.json", "overlap.json", "displacement.nii.gz"] {
        assert!(out.join(f).exists(), "{f} missing");
    }
    // Through the written mesh, not the transform.
    let (mean, max) = node_error(&out.join("mesh.vtk"));
    eprintln!("demo: node error mean {mean:.3} mm, max {max:.3} mm");
    assert!(mean <= DEMO_MEAN_NODE_ERROR_MM, "mean node error {mean} mm");
    assert!(max <= DEMO_MAX_NODE_ERROR_MM, "largest node error {max} mm");
    // The printed figure is the same one.
    let printed = text.lines().find(|l| l.trim_start().starts_with("after affine + MRF")).unwrap();
    let nums: Vec<f64> = printed.split_whitespace().filter_map(|w| w.parse().ok()).collect();
    assert!((nums[0] - mean).abs() < 6e-4 && (nums[1] - max).abs() < 6e-4, "{printed} vs {mean} {max}");
    bad(&["demo", "--threads", "0", "--out", s(&out)], "--threads must be at least 1");
}

#[test]
fn register_writes_the_results_and_reads_ras_meshes() {
    let dir = inputs();
    let params = tmp("params").join("quick.json");
    std::fs::write(&params, r#"{"stages": [{"levels": 2, "cycles": 2}]}"#).unwrap();
    let register = |mesh: &Path, frame: &str, out: &Path| {
        let o = run(&[
            "register",
            "--atlas-image",
            s(&dir.join("atlas_image.nii.gz")),
            "--atlas-mesh",
            s(mesh),
            "--mesh-frame",
            frame,
            "--atlas-mask",
            s(&dir.join("atlas_mask.nii.gz")),
            "--subject",
            s(&dir.join("subject.nii.gz")),
            "--subject-mask",
            s(&dir.join("subject_mask.nii.gz")),
            "--params",
            s(&params),
            "--threads",
            "2",
            "--out",
            s(out),
        ]);
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert_eq!(o.status.code(), Some(0), "{err}");
        assert!(o.stdout.is_empty());
        let last = err.lines().last().unwrap();
        assert!(last.starts_with("done in ") && last.contains("irregular before repair"), "{last}");
    };
    let lps = tmp("register-lps");
    register(&dir.join("atlas_mesh.vtk"), "lps", &lps);
    let (mean, max) = node_error(&lps.join("mesh.vtk"));
    eprintln!("register (quick): node error mean {mean:.3} mm, max {max:.3} mm");
    assert!(mean <= QUICK_MEAN_NODE_ERROR_MM, "mean node error {mean} mm");
    let reg: Value =
        serde_json::from_str(&std::fs::read_to_string(lps.join("registration.json")).unwrap()).unwrap();
    let kinds: Vec<bool> = reg["cycles"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["solver"].as_str().unwrap().starts_with("continuous refinement"))
        .collect();
    assert_eq!(kinds, [false, false, true, false, false, true], "two levels of two cycles, each refined");
    let overlap: Value =
        serde_json::from_str(&std::fs::read_to_string(lps.join("overlap.json")).unwrap()).unwrap();
    assert!(overlap["dice"].as_f64().unwrap() > 0.9, "{overlap}");

    // The same mesh in RAS (x and y negated) with --mesh-frame ras: the same morphed nodes.
    let mut ras = read_mesh(&dir.join("atlas_mesh.vtk"), &ReadOptions::default()).unwrap();
    for p in &mut ras.points {
        p[0] = -p[0];
        p[1] = -p[1];
    }
    let ras_file = tmp("ras").join("atlas_ras.vtk");
    write_mesh(&ras_file, &ras).unwrap();
    let from_ras = tmp("register-ras");
    register(&ras_file, "ras", &from_ras);
    let d = max_node_difference(&from_ras.join("mesh.vtk"), &lps.join("mesh.vtk"));
    eprintln!("register: RAS vs LPS nodes differ by {d:.2e} mm");
    assert!(d <= RAS_VS_LPS_MM, "{d} mm");

    // Bad input: a missing file, a bad parameter file, an unreadable mesh.
    let out = tmp("register-bad");
    let base = |mesh: &str, p: &str| {
        vec![
            "register".to_string(),
            "--atlas-image".into(),
            dir.join("atlas_image.nii.gz").display().to_string(),
            "--atlas-mesh".into(),
            mesh.to_string(),
            "--subject".into(),
            dir.join("subject.nii.gz").display().to_string(),
            "--params".into(),
            p.to_string(),
            "--out".into(),
            out.display().to_string(),
        ]
    };
    let call = |a: Vec<String>, want: &str| bad(&a.iter().map(String::as_str).collect::<Vec<_>>(), want);
    call(base(s(&dir.join("atlas_mesh.vtk")), s(&dir.join("none.json"))), "none.json");
    let typo = out.join("typo.json");
    std::fs::write(&typo, r#"{"stages": [{"lamda": 1}]}"#).unwrap();
    call(base(s(&dir.join("atlas_mesh.vtk")), s(&typo)), "lamda");
    call(base(s(&dir.join("subject.nii.gz")), s(&params)), "subject.nii.gz");
}

#[test]
fn bench_refuses_zero_threads() {
    bad(&["bench", "--threads", "0"], "--threads must be at least 1");
}

/// The whole `bench` (minutes: the tongue-sized case and the lung pair); run with `--ignored`.
#[test]
#[ignore]
fn bench_prints_its_figures() {
    let out = ok(&["bench", "--threads", "2"]);
    assert!(out.starts_with("atlasmorph bench — 2 rayon threads\n"), "{out}");
    assert!(out.contains("lung Dice"), "{out}");
}

//! The full flow: upload an atlas and a subject, create a job, follow it, download every result.

use std::time::Duration;

use futures_util::StreamExt;
use reqwest::multipart::Form;
use serde_json::{json, Value};

use crate::helpers::*;
use atlasmorph::io::mesh_formats::{read_mesh_bytes, MeshFormat, ReadOptions};

/// Largest node difference (mm) between the served mesh and `atlasmorph register`'s for the same
/// inputs and parameters.
const FLOW_VS_CLI_MM: f64 = 1e-6;

/// Mean node error (mm) of the built-in atlas on the demo subject with the quick parameters
/// (two FFD levels of two cycles, each refined), against the demo's known deformation through the
/// served mesh; measured 0.704, as `atlasmorph register` on the same inputs (tests/cli.rs); 0.897
/// without the refinement. The bound leaves 14 % for other compilers and processors.
const BUILTIN_QUICK_MEAN_NODE_ERROR_MM: f64 = 0.8;

/// A tiny HTTP receiver for callbacks: the bodies it got.
async fn callback_receiver() -> (String, tokio::sync::mpsc::UnboundedReceiver<Value>) {
    let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
    let app = axum::Router::new().route(
        "/hook",
        axum::routing::post(move |axum::Json(v): axum::Json<Value>| {
            let tx = tx.clone();
            async move {
                let _ = tx.send(v);
                "ok"
            }
        }),
    );
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let url = format!("http://{}/hook", l.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    (url, rx)
}

#[tokio::test]
async fn upload_atlas_and_subject_run_a_job_and_download_every_result() {
    let inputs = demo_inputs();
    // The callback receiver is on loopback: allowed explicitly.
    let app = spawn_app_with(
        &fresh_dir("flow"),
        &[
            ("ATLASMORPH_CALLBACK_ALLOWED_HOSTS", "127.0.0.1"),
            ("ATLASMORPH_CALLBACK_ALLOW_PRIVATE_ADDRESSES", "true"),
        ],
    )
    .await;
    let read = |n: &str| std::fs::read(inputs.join(n)).unwrap();

    // The atlas: image, mesh, mask and metadata.
    let form = Form::new()
        .part("image", part(read("atlas_image.nii.gz"), "atlas.nii.gz"))
        .part("mesh", part(read("atlas_mesh.vtk"), "tongue.vtk"))
        .part("mask", part(read("atlas_mask.nii.gz"), "mask.nii.gz"))
        .part(
            "metadata",
            part(
                serde_json::to_vec(&json!({"name": "uploaded tongue", "params": quick_params()})).unwrap(),
                "m.json",
            ),
        );
    let r = app.post_form("/v1/atlases", form).await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let atlas: Value = r.json().await.unwrap();
    assert_eq!(atlas["nodes"], 946);
    assert_eq!(atlas["elements"], 740);
    assert_eq!(atlas["has_mask"], true);
    assert_eq!(atlas["element_sets"].as_array().unwrap().len(), 21);
    let list: Value = app.get("/v1/atlases").await.json().await.unwrap();
    let ids: Vec<&str> =
        list["atlases"].as_array().unwrap().iter().map(|a| a["id"].as_str().unwrap()).collect();
    assert_eq!(ids, ["demo-tongue", atlas["id"].as_str().unwrap()]);

    let subject = app.upload_nifti(&inputs.join("subject.nii.gz")).await;
    let mask = app.upload_nifti(&inputs.join("subject_mask.nii.gz")).await;
    assert_eq!(subject["format"], "nifti");
    assert_eq!(subject["spacing"][2].as_f64().unwrap(), 5.0);
    let again: Value =
        app.get(&format!("/v1/volumes/{}", subject["id"].as_str().unwrap())).await.json().await.unwrap();
    assert_eq!(again, subject);

    let (hook, mut hooks) = callback_receiver().await;
    let (status, job) = app
        .create_job(&json!({
            "atlas_id": atlas["id"], "subject_volume_id": subject["id"], "subject_mask_volume_id": mask["id"],
            "label": "flow", "callback_url": hook,
        }))
        .await;
    assert_eq!(status, 202, "{job}");
    assert_eq!(job["state"], "queued");
    let id = job["id"].as_str().unwrap().to_string();

    // Follow the server-sent events to the end.
    let resp = app.client.get(app.url(&format!("/v1/jobs/{id}/events"))).send().await.unwrap();
    assert_eq!(resp.headers()["content-type"], "text/event-stream");
    let mut stream = resp.bytes_stream();
    let mut text = String::new();
    let deadline = tokio::time::Instant::now() + Duration::from_secs(300);
    while let Ok(Some(chunk)) = tokio::time::timeout_at(deadline, stream.next()).await {
        text.push_str(&String::from_utf8_lossy(&chunk.unwrap()));
    }
    let events: Vec<Value> = text
        .lines()
        .filter_map(|l| l.strip_prefix("data: "))
        .map(|d| serde_json::from_str(d).unwrap())
        .collect();
    let states: Vec<&str> = events.iter().map(|e| e["state"].as_str().unwrap()).collect();
    assert_eq!(states.last(), Some(&"succeeded"), "{states:?}");
    assert!(states.contains(&"running"), "{states:?}");
    let fractions: Vec<f64> = events.iter().map(|e| e["progress"]["fraction"].as_f64().unwrap()).collect();
    assert!(fractions.windows(2).all(|w| w[1] >= w[0]), "progress went back: {fractions:?}");
    assert!(events.iter().any(|e| e["progress"]["stage"] == "ffd"), "no ffd progress: {states:?}");

    let done = app.job(&id).await;
    assert_eq!(done["state"], "succeeded");
    assert_eq!(done["attempts"], 1);
    assert_eq!(done["summary"]["jacobian"]["non_positive_voxels"], 0);
    assert!(done["timings"]["run_seconds"].as_f64().unwrap() > 0.0);

    // Every mesh format parses back to the atlas' nodes and elements.
    for (fmt, mf) in [
        ("vtk", MeshFormat::Vtk),
        ("vtu", MeshFormat::Vtu),
        ("msh", MeshFormat::Gmsh),
        ("inp", MeshFormat::Abaqus),
        ("json", MeshFormat::Json),
    ] {
        let r = app.get(&format!("/v1/jobs/{id}/mesh?format={fmt}")).await;
        assert_eq!(r.status(), 200, "{fmt}");
        let bytes = r.bytes().await.unwrap();
        let mesh =
            read_mesh_bytes(&bytes, mf, &ReadOptions::default()).unwrap_or_else(|e| panic!("{fmt}: {e}"));
        assert_eq!(mesh.points.len(), 946, "{fmt}");
        assert_eq!(mesh.cells.len(), 740, "{fmt}");
    }
    // The same inputs and parameters through `atlasmorph register` give the same nodes.
    let cli_out = fresh_dir("flow-cli");
    let served = read_mesh_bytes(
        &app.get(&format!("/v1/jobs/{id}/mesh?format=vtk")).await.bytes().await.unwrap(),
        MeshFormat::Vtk,
        &ReadOptions::default(),
    )
    .unwrap();
    let cli = {
        let (inputs, out) = (inputs.clone(), cli_out.clone());
        tokio::task::spawn_blocking(move || {
            let params = out.join("params.json");
            std::fs::write(&params, quick_params().to_string()).unwrap();
            let o = std::process::Command::new(env!("CARGO_BIN_EXE_atlasmorph"))
                .arg("register")
                .args(["--atlas-image".as_ref(), inputs.join("atlas_image.nii.gz").as_os_str()])
                .args(["--atlas-mesh".as_ref(), inputs.join("atlas_mesh.vtk").as_os_str()])
                .args(["--atlas-mask".as_ref(), inputs.join("atlas_mask.nii.gz").as_os_str()])
                .args(["--subject".as_ref(), inputs.join("subject.nii.gz").as_os_str()])
                .args(["--subject-mask".as_ref(), inputs.join("subject_mask.nii.gz").as_os_str()])
                .args(["--params".as_ref(), params.as_os_str()])
                .args(["--threads", "2", "--out"])
                .arg(&out)
                .output()
                .unwrap();
            assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
            atlasmorph::io::mesh_formats::read_mesh(&out.join("mesh.vtk"), &ReadOptions::default()).unwrap()
        })
        .await
        .unwrap()
    };
    assert_eq!(served.cells, cli.cells);
    let d = served
        .points
        .iter()
        .zip(&cli.points)
        .flat_map(|(p, q)| (0..3).map(move |k| (p[k] - q[k]).abs()))
        .fold(0.0, f64::max);
    // Measured 0 mm: the same computation, written to the same digits.
    assert!(d <= FLOW_VS_CLI_MM, "the served mesh is {d} mm from the CLI's");
    let (s, code) = problem(app.get(&format!("/v1/jobs/{id}/mesh?format=xyz")).await).await;
    assert_eq!((s, code.as_str()), (400, "invalid_request"), "an unknown mesh format");
    // Volumes are not listed (README): the collection takes POST only.
    assert_eq!(app.get("/v1/volumes").await.status(), 405);
    let feb = app.get(&format!("/v1/jobs/{id}/mesh?format=feb")).await;
    assert_eq!(feb.status(), 200);
    assert!(feb.text().await.unwrap().contains("<febio_spec"));

    let quality: Value = app.get(&format!("/v1/jobs/{id}/quality")).await.json().await.unwrap();
    assert_eq!(quality["irregular"], 0, "{quality}");
    assert_eq!(quality["elements"]["total"], 740, "{quality}");
    let reg: Value = app.get(&format!("/v1/jobs/{id}/registration")).await.json().await.unwrap();
    assert!(!reg["cycles"].as_array().unwrap().is_empty());
    let overlap: Value = app.get(&format!("/v1/jobs/{id}/overlap")).await.json().await.unwrap();
    assert!(overlap["dice"].as_f64().unwrap() > 0.9, "{overlap}");

    for path in ["displacement", "warped-atlas"] {
        let r = app.get(&format!("/v1/jobs/{id}/{path}")).await;
        assert_eq!(r.status(), 200);
        let img = atlasmorph::io::nifti::read_nifti_bytes(&r.bytes().await.unwrap()).unwrap();
        assert_eq!(
            &img.shape[..3],
            subject["shape"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v.as_u64().unwrap() as usize)
                .collect::<Vec<_>>()
                .as_slice(),
            "{path}"
        );
    }
    for plane in ["sagittal", "coronal", "axial"] {
        let r = app.get(&format!("/v1/jobs/{id}/preview.png?plane={plane}")).await;
        assert_eq!(r.status(), 200);
        assert_eq!(r.headers()["content-type"], "image/png");
        assert_eq!(&r.bytes().await.unwrap()[..8], b"\x89PNG\r\n\x1a\n");
    }
    let (s, code) = problem(app.get(&format!("/v1/jobs/{id}/preview.png?plane=oblique")).await).await;
    assert_eq!((s, code.as_str()), (400, "invalid_request"));

    // The callback got the final job, once.
    let hook = tokio::time::timeout(Duration::from_secs(20), hooks.recv()).await.unwrap().unwrap();
    assert_eq!(hook["id"], id.as_str());
    assert_eq!(hook["state"], "succeeded");
    // Its delivery has ended (counted by the server): nothing else came.
    wait_callbacks(&app, "delivered", 1).await;
    assert!(hooks.try_recv().is_err(), "the callback came twice");

    // Listing and metrics see it.
    let list: Value = app.get("/v1/jobs?state=succeeded").await.json().await.unwrap();
    assert_eq!(list["jobs"][0]["id"], id.as_str());
    let metrics = app.get("/metrics").await.text().await.unwrap();
    assert!(metrics.contains("atlasmorph_jobs{state=\"succeeded\"} 1"), "{metrics}");
    assert!(metrics.contains("atlasmorph_http_request_duration_seconds"), "{metrics}");
    assert!(metrics.contains("atlasmorph_stage_seconds_count{stage=\"affine\"} 1"), "{metrics}");
}

#[tokio::test]
async fn the_builtin_atlas_registers_the_demo_subject() {
    let inputs = demo_inputs();
    let app = spawn_app().await;
    let a: Value = app.get("/v1/atlases/demo-tongue").await.json().await.unwrap();
    assert_eq!(a["builtin"], true);
    assert_eq!(a["nodes"], 946);
    let subject = app.upload_nifti(&inputs.join("subject.nii.gz")).await;
    // The paper's experiment after surgery as the job's FE model, solved on the worker when CalculiX
    // is here (always under CI=true).
    let simulate = atlasmorph::fe::run::find_ccx().is_some();
    assert!(simulate || std::env::var("CI").as_deref() != Ok("true"), "ccx is missing under CI=true");
    let fe_model = json!({"activate": ["GGP=0.1"], "passive": ["GGP:right"], "simulate": simulate});
    for (bad, status, want) in [
        (json!({"activate": ["XX=0.1"]}), 422, "no muscle 'XX'"),
        (json!({"activate": ["GGP=0.9"]}), 422, "must be a contraction"),
        (json!({"solver": "febio", "simulate": true}), 422, "needs solver 'calculix'"),
        (json!({"solver": "abaqus"}), 400, "unknown variant `abaqus`"),
        (json!({"activate": "GGP=0.1"}), 400, "expected a sequence"),
        (json!({"gravity": true, "color": 1}), 400, "color"),
    ] {
        let r = app
            .post_json(
                "/v1/jobs",
                &json!({"atlas_id": "demo-tongue", "subject_volume_id": subject["id"], "fe_model": bad}),
            )
            .await;
        assert_eq!(r.status().as_u16(), status, "{bad}");
        let body: Value = r.json().await.unwrap();
        assert!(body["detail"].as_str().unwrap().contains(want), "{bad}: {body}");
    }
    let (s, job) = app
        .create_job(&json!({"atlas_id": "demo-tongue", "subject_volume_id": subject["id"], "params": quick_params(), "priority": "batch", "fe_model": fe_model}))
        .await;
    assert_eq!(s, 202, "{job}");
    assert_eq!(job["links"]["fe_model"], format!("/v1/jobs/{}/fe-model", job["id"].as_str().unwrap()));
    let id = job["id"].as_str().unwrap();
    let done = app.wait_state(id, &["succeeded", "failed"], Duration::from_secs(300)).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    assert_eq!(done["priority"], "batch");
    // The demo subject has a known answer: the served mesh's nodes against it.
    let atlas = atlasmorph::demo::demo_atlas().unwrap();
    let truth = atlasmorph::demo::demo_truth(&atlas);
    let bytes = app.get(&format!("/v1/jobs/{id}/mesh?format=json")).await.bytes().await.unwrap();
    let mesh = read_mesh_bytes(&bytes, MeshFormat::Json, &ReadOptions::default()).unwrap();
    assert_eq!(mesh.cells, atlas.mesh.cells);
    let mean = atlas
        .mesh
        .points
        .iter()
        .zip(&mesh.points)
        .map(|(y, p)| {
            let t = truth.apply(*y);
            ((p[0] - t[0]).powi(2) + (p[1] - t[1]).powi(2) + (p[2] - t[2]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / mesh.points.len() as f64;
    eprintln!("built-in atlas, quick parameters: mean node error {mean:.3} mm");
    assert!(mean <= BUILTIN_QUICK_MEAN_NODE_ERROR_MM, "mean node error {mean} mm");
    // No masks: no overlap.
    let (s, code) = problem(app.get(&format!("/v1/jobs/{id}/overlap")).await).await;
    assert_eq!((s, code.as_str()), (404, "no_such_result"));
    check_fe_model(&app, id, &mesh, simulate).await;
}

/// The job's FE model: the CalculiX folder of the served mesh with the job's activation (solved on
/// the worker when `simulate`), and the same model for FEBio on request.
async fn check_fe_model(app: &TestApp, id: &str, mesh: &atlasmorph::mesh::Mesh, simulate: bool) {
    let unzip = |bytes: &[u8]| -> std::collections::BTreeMap<String, Vec<u8>> {
        let mut z = zip::ZipArchive::new(std::io::Cursor::new(bytes.to_vec())).unwrap();
        (0..z.len())
            .map(|i| {
                let mut f = z.by_index(i).unwrap();
                let mut v = Vec::new();
                std::io::Read::read_to_end(&mut f, &mut v).unwrap();
                (f.name().unwrap().to_string(), v)
            })
            .collect()
    };
    let r = app.get(&format!("/v1/jobs/{id}/fe-model")).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/zip");
    let files = unzip(&r.bytes().await.unwrap());
    let model: Value = serde_json::from_slice(&files["fe_model.json"]).unwrap();
    assert_eq!(model["solver"], "calculix");
    assert_eq!(model["spec"]["activations"][0]["level"], 0.1);
    assert_eq!(model["spec"]["passive"][0]["side"], "right");
    // The left GGp only: the 49 elements of GGP_L.
    assert_eq!(model["contents"]["active_elements"], 49);
    let deck = String::from_utf8(files["model.inp"].clone()).unwrap();
    let vtu = files["mesh.vtu"].clone();
    let served = read_mesh_bytes(&vtu, MeshFormat::Vtu, &ReadOptions::default()).unwrap();
    let gap = |a: &atlasmorph::mesh::Mesh| {
        assert_eq!(a.points.len(), mesh.points.len());
        a.points
            .iter()
            .zip(&mesh.points)
            .map(|(p, q)| (0..3).map(|k| (p[k] - q[k]).abs()).fold(0.0, f64::max))
            .fold(0.0, f64::max)
    };
    assert!(gap(&served) < 1e-9, "the model is of the job's mesh: {} mm apart", gap(&served));
    assert_eq!(deck.matches("*ORIENTATION").count(), 49);
    if simulate {
        let s: Value = app.get(&format!("/v1/jobs/{id}/simulation")).await.json().await.unwrap();
        assert_eq!(s["converged"], true, "{s}");
        assert_eq!(s["max_fixed_displacement_mm"], 0.0, "{s}");
        // The activated left half moves more than the passive right (the paper's asymmetry).
        let rl = &s["displacement"]["right_left_mean_mm"];
        assert!(rl[0].as_f64().unwrap() < rl[1].as_f64().unwrap(), "{s}");
        assert!(files.contains_key("result.vtu") && files.contains_key("summary.json"), "{:?}", files.keys());
        let job = app.job(id).await;
        assert_eq!(job["summary"]["simulation"]["converged"], true);
    } else {
        let (s, code) = problem(app.get(&format!("/v1/jobs/{id}/simulation")).await).await;
        assert_eq!((s, code.as_str()), (404, "no_such_result"));
    }
    // The same model for FEBio, made on request and kept.
    for _ in 0..2 {
        let r = app.get(&format!("/v1/jobs/{id}/fe-model?solver=febio")).await;
        assert_eq!(r.status(), 200);
        let cd = r.headers()["content-disposition"].to_str().unwrap().to_string();
        assert!(cd.contains(&format!("{id}_fe_model_febio.zip")), "{cd}");
        let files = unzip(&r.bytes().await.unwrap());
        let feb = read_mesh_bytes(&files["model.feb"], MeshFormat::Febio, &ReadOptions::default()).unwrap();
        assert!(gap(&feb) < 1e-9, "FEBio nodes {} mm from the job's", gap(&feb));
        let model: Value = serde_json::from_slice(&files["fe_model.json"]).unwrap();
        assert_eq!(
            (model["solver"].as_str(), model["contents"]["active_elements"].as_u64()),
            (Some("febio"), Some(49))
        );
        assert!(!files.contains_key("result.vtu"));
    }
    let (s, code) = problem(app.get(&format!("/v1/jobs/{id}/fe-model?solver=abaqus")).await).await;
    assert_eq!((s, code.as_str()), (400, "invalid_request"));
}

#[tokio::test]
async fn operations_routes_answer() {
    let app = spawn_app().await;
    let h: Value = app.get("/healthz").await.json().await.unwrap();
    assert_eq!(h["status"], "ok");
    let doc: Value = app.get("/openapi.json").await.json().await.unwrap();
    assert_eq!(doc, serde_json::from_str::<Value>(&atlasmorph::service::openapi::document_json()).unwrap());
    // The API page and its assets are served by the process itself (no CDN).
    let page = app.get("/docs/").await;
    assert_eq!(page.status(), 200);
    let html = page.text().await.unwrap();
    assert!(html.contains("swagger-ui"), "{html}");
    for src in html.split("src=\"").skip(1).filter_map(|s| s.split('"').next()) {
        assert!(!src.starts_with("http"), "the docs page loads {src} from elsewhere");
        let url = if src.starts_with('/') {
            src.to_string()
        } else {
            format!("/docs/{}", src.trim_start_matches("./"))
        };
        assert_eq!(app.get(&url).await.status(), 200, "{url}");
    }
    let m = app.get("/metrics").await;
    assert!(m.headers()["content-type"].to_str().unwrap().starts_with("text/plain"));
    assert!(m.text().await.unwrap().contains("atlasmorph_queue_depth 0"));
}

/// An atlas uploaded with a muscle file has fibres and its FE material; its jobs' models activate
/// muscles with that material. Bad muscle files and materials are refused with what is wrong.
#[tokio::test]
async fn an_atlas_with_muscles_and_a_material_makes_active_fe_models() {
    let inputs = demo_inputs();
    let app = spawn_app().await;
    let read = |n: &str| std::fs::read(inputs.join(n)).unwrap();
    let upload = |muscles: Option<Vec<u8>>, meta: Value| {
        let mut form = Form::new()
            .part("image", part(read("atlas_image.nii.gz"), "atlas.nii.gz"))
            .part("mesh", part(read("atlas_mesh.vtk"), "tongue.vtk"))
            .part("metadata", part(serde_json::to_vec(&meta).unwrap(), "m.json"));
        if let Some(m) = muscles {
            form = form.part("muscles", part(m, "tongue_muscles.json"));
        }
        app.post_form("/v1/atlases", form)
    };
    let muscles = atlasmorph::demo::TONGUE_MUSCLES_JSON.to_vec();
    let r = upload(Some(muscles.clone()), json!({"fe_material": {"c10_pa": 2000.0}})).await;
    assert_eq!(r.status(), 201, "{}", r.text().await.unwrap());
    let atlas: Value = r.json().await.unwrap();
    assert_eq!(atlas["has_fibres"], true);
    assert_eq!(atlas["fe_material"]["c10_pa"], 2000.0);
    assert_eq!(atlas["fe_material"]["c20_pa"], 486.0, "the fields not given keep the paper's values");
    let plain: Value = upload(None, json!({})).await.json().await.unwrap();
    assert_eq!(plain["has_fibres"], false);
    let mut far = serde_json::from_slice::<Value>(&muscles).unwrap();
    far["muscles"][0]["cells"][0] = json!(99_999);
    for (muscles, meta, status, want) in [
        (Some(serde_json::to_vec(&far).unwrap()), json!({}), 422, "cell 99999 does not exist"),
        (Some(b"not json".to_vec()), json!({}), 422, "muscles part"),
        (None, json!({"fe_material": {"c10_pa": -1.0}}), 422, "shear modulus"),
        (None, json!({"fe_material": {"c1": 2}}), 400, "unknown field `c1`"),
    ] {
        let r = upload(muscles, meta.clone()).await;
        assert_eq!(r.status().as_u16(), status, "{meta}");
        let body: Value = r.json().await.unwrap();
        assert!(body["detail"].as_str().unwrap().contains(want), "{meta}: {body}");
    }
    let subject = app.upload_nifti(&inputs.join("subject.nii.gz")).await;
    let fe_model = json!({"activate": ["GGP=0.1"]});
    let (s, job) = app
        .create_job(
            &json!({"atlas_id": atlas["id"], "subject_volume_id": subject["id"], "fe_model": fe_model}),
        )
        .await;
    assert_eq!(s, 202, "{job}");
    assert_eq!(job["fe_model"]["spec"]["material"]["c10_pa"], 2000.0);
    assert_eq!(job["fe_model"]["solver"], "calculix");
    let r = app
        .post_json(
            "/v1/jobs",
            &json!({"atlas_id": plain["id"], "subject_volume_id": subject["id"], "fe_model": fe_model}),
        )
        .await;
    assert_eq!(r.status(), 422);
    let body: Value = r.json().await.unwrap();
    assert!(body["detail"].as_str().unwrap().contains("has no muscle fibres"), "{body}");
}

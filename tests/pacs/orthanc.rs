//! A real PACS: an Orthanc started by the test (temp folder, free ports, its DICOMweb plugin)
//! pushes a series to us by C-STORE (`/modalities/{id}/store`) and by STOW-RS
//! (`/dicom-web/servers/{id}/stow`, where Orthanc checks the ReferencedSOPSequence count); both
//! become jobs, and each job's results come back into that Orthanc, in the source study, as a new
//! M3D series whose STL bytes are our mesh's surface. An Orthanc stopped during the export gets
//! the results after its restart.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use serde_json::{json, Value};

use crate::helpers::{create_token, fresh_dir, http_client, TestApp};
use crate::support::*;

const DICOMWEB_PLUGIN: &str = "/usr/share/orthanc/plugins/libOrthancDicomWeb.so";

/// Orthanc, or `None` to skip (a failure under `CI=true`).
fn orthanc_binary() -> Option<PathBuf> {
    let bin = ["/usr/sbin/Orthanc", "/usr/bin/Orthanc"].iter().map(PathBuf::from).find(|p| p.is_file());
    let ok = bin.is_some() && Path::new(DICOMWEB_PLUGIN).is_file();
    if !ok {
        assert!(
            std::env::var("CI").as_deref() != Ok("true"),
            "Orthanc with its DICOMweb plugin is not installed; .ci/run installs it"
        );
        eprintln!("skipped: Orthanc (orthanc, orthanc-dicomweb) not installed");
        return None;
    }
    bin
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

struct Orthanc {
    bin: PathBuf,
    config: PathBuf,
    http: u16,
    child: Option<Child>,
    client: reqwest::Client,
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        self.stop();
    }
}

impl Orthanc {
    fn start(bin: PathBuf, dir: &Path, us: &TestApp, token: &str, (http, dicom): (u16, u16)) -> Orthanc {
        let (host, port) = dimse(us);
        let config = json!({
            "Name": "atlasmorph-test",
            "StorageDirectory": dir.join("storage"),
            "IndexDirectory": dir.join("index"),
            "HttpPort": http,
            "DicomPort": dicom,
            "DicomAet": "ORTHANC",
            "RemoteAccessAllowed": false,
            "AuthenticationEnabled": false,
            "DicomAlwaysAllowStore": true,
            "Plugins": [DICOMWEB_PLUGIN],
            "DicomModalities": { "atlasmorph": [AE, host, port.parse::<u16>().unwrap()] },
            "DicomWeb": {
                "Enable": true,
                "Root": "/dicom-web/",
                "Servers": { "atlasmorph": {
                    "Url": format!("{}/dicomweb/", us.base),
                    "HttpHeaders": { "Authorization": format!("Bearer {token}") }
                } }
            }
        });
        let file = dir.join("orthanc.json");
        std::fs::write(&file, serde_json::to_vec_pretty(&config).unwrap()).unwrap();
        let mut o =
            Orthanc { bin, config: file, http, child: None, client: http_client(reqwest::Client::builder()) };
        o.restart();
        o
    }

    fn url(&self, path: &str) -> String {
        format!("http://127.0.0.1:{}{path}", self.http)
    }

    fn restart(&mut self) {
        let log = std::fs::File::create(self.config.with_extension("log")).unwrap();
        let child = Command::new(&self.bin)
            .arg(&self.config)
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .expect("start Orthanc");
        self.child = Some(child);
        let t = Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", self.http)).is_err() {
            assert!(t.elapsed() < Duration::from_secs(60), "Orthanc did not start");
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    async fn get(&self, path: &str) -> Value {
        self.client.get(self.url(path)).send().await.unwrap().json().await.unwrap()
    }

    async fn post(&self, path: &str, body: Vec<u8>) -> (u16, Value) {
        let r = self.client.post(self.url(path)).body(body).send().await.unwrap();
        let s = r.status().as_u16();
        (s, r.json().await.unwrap_or(Value::Null))
    }
}

/// Wait for the job of the newest revision of `tenant`'s series (by token) and for its export.
async fn job_of_newest_series(app: &TestApp, token: &str) -> Value {
    let t = Instant::now();
    loop {
        let r = app.client.get(app.url("/v1/dicom/series")).bearer_auth(token).send().await.unwrap();
        let v: Value = r.json().await.unwrap();
        if let Some(job) = v["series"][0]["job_id"].as_str() {
            return json!(job);
        }
        assert!(t.elapsed() < Duration::from_secs(120), "no routed job: {v}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
}

async fn wait_export(app: &TestApp, token: &str, job: &str, want: &str, timeout: Duration) -> Value {
    let t = Instant::now();
    loop {
        let r = app.client.get(app.url(&format!("/v1/jobs/{job}"))).bearer_auth(token).send().await.unwrap();
        let j: Value = r.json().await.unwrap();
        assert_ne!(j["state"], "failed", "{j}");
        let exports = j["exports"].as_array().cloned().unwrap_or_default();
        if exports.len() == 2 && exports.iter().all(|e| e["state"] == want) {
            return j;
        }
        assert!(
            t.elapsed() < timeout,
            "export not {want}: {j}; log {}",
            app.dir.join("server.log").display()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
}

/// The M3D series of `study` in Orthanc (its Orthanc ids).
async fn m3d_series(o: &Orthanc, study_uid: &str) -> Vec<String> {
    let (_, found) = o
        .post(
            "/tools/find",
            serde_json::to_vec(&json!({
        "Level": "Series", "Query": {"StudyInstanceUID": study_uid, "Modality": "M3D"}}))
            .unwrap(),
        )
        .await;
    found.as_array().unwrap().iter().map(|v| v.as_str().unwrap().to_string()).collect()
}

/// The STL our mesh surface gives for a job.
async fn our_stl(app: &TestApp, token: &str, job: &str) -> Vec<u8> {
    let r = app
        .client
        .get(app.url(&format!("/v1/jobs/{job}/mesh?format=vtk")))
        .bearer_auth(token)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let path = app.dir.join(format!("{job}.vtk"));
    std::fs::write(&path, r.bytes().await.unwrap()).unwrap();
    let mesh = atlasmorph::io::mesh_formats::read_mesh(&path, &Default::default()).unwrap();
    let t = atlasmorph::mesh::surface::outer_triangles(&mesh);
    assert!(t.len() > 100, "a surface of {} triangles", t.len());
    atlasmorph::io::mesh_formats::stl::stl_binary(&t, "atlasmorph: morphed mesh outer surface, LPS mm")
}

/// The EncapsulatedDocument of the one instance of an Orthanc series, cut to its length.
async fn stl_in_orthanc(o: &Orthanc, series: &str) -> Vec<u8> {
    let instances = o.get(&format!("/series/{series}/instances")).await;
    let id = instances[0]["ID"].as_str().unwrap();
    let bytes =
        o.client.get(o.url(&format!("/instances/{id}/file"))).send().await.unwrap().bytes().await.unwrap();
    let obj = dicom_object::from_reader(&bytes[128..]).unwrap();
    use dicom_dictionary_std::tags;
    assert_eq!(obj.element(tags::MODALITY).unwrap().to_str().unwrap().trim(), "M3D");
    let len = obj.element(tags::ENCAPSULATED_DOCUMENT_LENGTH).unwrap().to_int::<u32>().unwrap() as usize;
    let doc = obj.element(tags::ENCAPSULATED_DOCUMENT).unwrap().to_bytes().unwrap();
    doc[..len].to_vec()
}

#[tokio::test]
async fn orthanc_pushes_by_c_store_and_stow_and_receives_each_jobs_surface_even_after_a_restart() {
    let Some(bin) = orthanc_binary() else { return };
    let dir = fresh_dir("orthanc");
    let (pacs_token, web_token) = (create_token(&dir, "pacs"), create_token(&dir, "web"));
    let orthanc_dir = dir.join("orthanc");
    std::fs::create_dir_all(&orthanc_dir).unwrap();
    // Our peers are the Orthanc below, by its DICOMweb side ("orthanc") and by its DIMSE side
    // ("orthanc-dimse": C-STORE for the results, C-GET for retrieval); ports known before it starts.
    let (orthanc_http, orthanc_dicom) = (free_port(), free_port());
    let peers = format!(
        "[[dicom.peers]]\nname = \"orthanc\"\ndicomweb_url = \"http://127.0.0.1:{orthanc_http}/dicom-web/\"\n\
         [[dicom.peers]]\nname = \"orthanc-dimse\"\nae_title = \"ORTHANC\"\nhost = \"127.0.0.1\"\nport = {orthanc_dicom}\n"
    );
    let config = dicom_config(2, "").replace("tenant = \"local\"", "tenant = \"pacs\"").replace(
        "priority = \"interactive\"",
        "priority = \"interactive\"\nsend_results_to = [\"orthanc\", \"orthanc-dimse\"]",
    ) + &peers;
    let app = spawn_pacs_in(&dir, &config).await;
    let mut o = Orthanc::start(bin, &orthanc_dir, &app, &web_token, (orthanc_http, orthanc_dicom));

    // The MR series into Orthanc, then from Orthanc to us by C-STORE.
    let mr = files(&series_dir("mr_siemens_t1_sag_35sl"));
    for f in &mr {
        let (s, _) = o.post("/instances", std::fs::read(f).unwrap()).await;
        assert_eq!(s, 200);
    }
    let study_uid = atlasmorph::io::dicom::identity::read_identity(&mr[0]).unwrap().study_instance_uid;
    let series_ids = o.get("/series").await;
    let orthanc_series = series_ids[0].as_str().unwrap().to_string();
    let (s, v) = o.post("/modalities/atlasmorph/store", orthanc_series.clone().into_bytes()).await;
    assert_eq!(s, 200, "{v}");
    let job = job_of_newest_series(&app, &pacs_token).await;
    let job = job.as_str().unwrap();
    let j = wait_export(&app, &pacs_token, job, "sent", Duration::from_secs(900)).await;
    assert_eq!(j["source"]["via"], "dimse");
    assert_eq!(j["source"]["calling_ae"], "ORTHANC");
    assert_eq!(j["source"]["study_instance_uid"], study_uid.as_str());
    // Both peers (STOW-RS and C-STORE) got the surface and three previews.
    assert_eq!(j["exports"][0]["peer"], "orthanc");
    assert_eq!(j["exports"][1]["peer"], "orthanc-dimse");
    for e in j["exports"].as_array().unwrap() {
        assert_eq!(e["instances"], 4, "the surface and three previews: {j}");
    }
    let m3d = m3d_series(&o, &study_uid).await;
    assert_eq!(m3d.len(), 2, "one M3D series in the source study per peer");
    let ours = our_stl(&app, &pacs_token, job).await;
    for s in &m3d {
        assert_eq!(stl_in_orthanc(&o, s).await, ours, "the STL is our surface");
    }

    // Pull: the same series fetched from Orthanc by WADO-RS is one volume of 35 slices.
    let series_uid = atlasmorph::io::dicom::identity::read_identity(&mr[0]).unwrap().series_instance_uid;
    let r = app
        .client
        .post(app.url("/v1/volumes/retrieve"))
        .bearer_auth(&pacs_token)
        .json(&json!({"peer": "orthanc", "study_instance_uid": study_uid, "series_instance_uid": series_uid}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 201);
    let v: Value = r.json().await.unwrap();
    assert_eq!(v["volumes"].as_array().unwrap().len(), 1, "{v}");
    assert_eq!(v["volumes"][0]["shape"][2], 35, "{v}");
    assert_eq!(v["volumes"][0]["series_instance_uid"], series_uid.as_str());
    let r = app
        .client
        .post(app.url("/v1/volumes/retrieve"))
        .bearer_auth(&pacs_token)
        .json(&json!({"peer": "nobody", "study_instance_uid": study_uid, "series_instance_uid": series_uid}))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404, "only configured peers can be named");
    // The same by C-GET from the peer's DIMSE side.
    let r = app
        .client
        .post(app.url("/v1/volumes/retrieve"))
        .bearer_auth(&pacs_token)
        .json(&json!({"peer": "orthanc-dimse", "study_instance_uid": study_uid, "series_instance_uid": series_uid}))
        .send()
        .await
        .unwrap();
    let s = r.status();
    let v: Value = r.json().await.unwrap();
    assert_eq!(s, 201, "{v}");
    assert_eq!(v["volumes"][0]["shape"][2], 35, "{v}");

    // The same series by STOW-RS (another tenant's token, so it is a series of its own); Orthanc
    // checks the 00081199 count. Then Orthanc goes down before the job's results are ready.
    let (s, v) = o
        .post(
            "/dicom-web/servers/atlasmorph/stow",
            serde_json::to_vec(&json!({"Resources": [orthanc_series]})).unwrap(),
        )
        .await;
    assert_eq!(s, 200, "Orthanc's STOW-RS client was satisfied: {v}");
    o.stop();
    let job2 = job_of_newest_series(&app, &web_token).await;
    let job2 = job2.as_str().unwrap().to_string();
    assert_ne!(job2, job);
    // It fails to reach Orthanc at least once, then Orthanc is back and receives it.
    let t = Instant::now();
    loop {
        let r = app
            .client
            .get(app.url(&format!("/v1/jobs/{job2}")))
            .bearer_auth(&web_token)
            .send()
            .await
            .unwrap();
        let j: Value = r.json().await.unwrap();
        let e = j["exports"].as_array().cloned().unwrap_or_default();
        if e.len() == 2
            && e.iter().all(|x| x["attempts"].as_u64().unwrap_or(0) >= 1 && x["state"] == "pending")
        {
            assert!(e[0]["error"].as_str().unwrap_or("").contains("STOW-RS"), "{j}");
            assert!(e[1]["error"].as_str().unwrap_or("").contains("C-STORE"), "{j}");
            break;
        }
        assert_ne!(j["exports"][0]["state"], "sent", "sent to a stopped Orthanc: {j}");
        assert!(t.elapsed() < Duration::from_secs(900), "{j}");
        tokio::time::sleep(Duration::from_millis(300)).await;
    }
    o.restart();
    let j = wait_export(&app, &web_token, &job2, "sent", Duration::from_secs(120)).await;
    assert_eq!(j["source"]["via"], "stow");
    assert_eq!(
        m3d_series(&o, &study_uid).await.len(),
        4,
        "the second job's surfaces arrived after the restart"
    );
    let all: Vec<PathBuf> = mr.clone();
    log_has_none(&app, &patient_values(&all));
}

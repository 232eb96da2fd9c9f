//! The DIMSE listener with dcmtk as the sender.

use std::process::Command;
use std::time::Duration;

use crate::support::*;

/// Seconds a test series stays open after its last instance.
const QUIET: u64 = 2;

#[tokio::test]
async fn echoscu_passes_and_strangers_are_rejected() {
    let Some(echo) = dcmtk("echoscu") else { return };
    let app = spawn_pacs("echo", &dicom_config(QUIET, "")).await;
    let ok = run(&echo, &app, SENDER, AE, &[]);
    assert!(ok.status.success(), "echoscu: {}", String::from_utf8_lossy(&ok.stderr));
    // Three C-ECHOs in one association (dcmtk), then ours with chosen MessageIDs: each response
    // answers its request's MessageID.
    let repeated = run(&echo, &app, SENDER, AE, &["-v", "--repeat", "3"]);
    let text =
        String::from_utf8_lossy(&repeated.stdout).to_string() + &String::from_utf8_lossy(&repeated.stderr);
    assert!(
        repeated.status.success() && text.matches("Received Echo Response (Success)").count() == 3,
        "{text}"
    );
    for id in [7u16, 4242, 65535] {
        assert_eq!(echo_answered_to(&app, id).await, (id, 0x8030, 0x0000));
    }
    let unknown_calling = run(&echo, &app, "INTRUDER", AE, &[]);
    assert!(!unknown_calling.status.success(), "a calling AE outside allowed_calling_aes is rejected");
    let text = String::from_utf8_lossy(&unknown_calling.stderr).to_string()
        + &String::from_utf8_lossy(&unknown_calling.stdout);
    assert!(text.contains("Calling AE Title Not Recognized"), "{text}");
    let wrong_called = run(&echo, &app, SENDER, "SOMEONEELSE", &[]);
    assert!(!wrong_called.status.success(), "an association must call our AE title");
    let text = String::from_utf8_lossy(&wrong_called.stderr).to_string()
        + &String::from_utf8_lossy(&wrong_called.stdout);
    assert!(text.contains("Called AE Title Not Recognized"), "{text}");
}

#[tokio::test]
async fn each_series_becomes_one_volume_and_a_routed_mr_series_a_succeeded_job() {
    let Some(store) = dcmtk("storescu") else { return };
    let app = spawn_pacs("store", &dicom_config(QUIET, "")).await;
    for name in ["ct_philips_neck_10sl", "mr_siemens_t1_sag_35sl"] {
        let out = storescu(&store, &app, &[&series_dir(name)]);
        assert!(out.status.success(), "storescu {name}: {}", String::from_utf8_lossy(&out.stderr));
    }
    let series = wait_series(&app, 2, Duration::from_secs(120)).await;
    assert_eq!(series.len(), 2, "{series:?}");
    for name in ["ct_philips_neck_10sl", "mr_siemens_t1_sag_35sl"] {
        let want = expected(name);
        let s =
            series.iter().find(|s| s["modality"] == want["modality"]).unwrap_or_else(|| panic!("{series:?}"));
        assert_eq!(s["state"], "closed", "{s}");
        assert_eq!(s["instances"], want["n_files"], "{s}");
        assert_eq!(s["via"], "dimse");
        assert_eq!(s["calling_ae"], SENDER);
        let volume: serde_json::Value =
            app.get(&format!("/v1/volumes/{}", s["volume_id"].as_str().unwrap())).await.json().await.unwrap();
        assert_eq!(volume["series_instance_uid"], s["series_instance_uid"]);
        let shape: Vec<u64> =
            volume["shape"].as_array().unwrap().iter().map(|v| v.as_u64().unwrap()).collect();
        assert_eq!(
            shape[..3],
            [
                want["columns"].as_u64().unwrap(),
                want["rows"].as_u64().unwrap(),
                want["n_files"].as_u64().unwrap()
            ],
            "{volume}"
        );
        // The same geometry as the reference (pydicom) records: spacing in mm along i, j, k.
        let spacing: Vec<f64> =
            volume["spacing"].as_array().unwrap().iter().map(|v| v.as_f64().unwrap()).collect();
        let px = want["pixel_spacing_row_col_mm"].as_array().unwrap();
        assert!((spacing[0] - px[1].as_f64().unwrap()).abs() < 1e-4, "{spacing:?}");
        assert!(
            (spacing[2] - want["slice_spacing_from_ipp_mm"].as_f64().unwrap()).abs() < 1e-3,
            "{spacing:?}"
        );
        if want["modality"] == "MR" {
            assert_eq!(s["route"], "mr-to-tongue");
            let job_id = s["job_id"].as_str().unwrap_or_else(|| panic!("the MR rule queued no job: {s}"));
            let job = app.wait_state(job_id, &["succeeded", "failed"], Duration::from_secs(600)).await;
            assert_eq!(job["state"], "succeeded", "{job}");
            assert_eq!(job["subject_volume_id"], s["volume_id"]);
            assert_eq!(job["priority"], "interactive");
            let source = &job["source"];
            assert_eq!(source["via"], "dimse");
            assert_eq!(source["calling_ae"], SENDER);
            assert_eq!(source["series_instance_uid"], s["series_instance_uid"]);
            assert_eq!(source["study_instance_uid"], s["study_instance_uid"]);
            assert_eq!(source["series_id"], s["id"]);
            assert_eq!(source["route"], "mr-to-tongue");
        } else {
            assert!(s["job_id"].is_null() && s["route"].is_null(), "no rule matches CT: {s}");
        }
    }
    let all: Vec<_> = ["ct_philips_neck_10sl", "mr_siemens_t1_sag_35sl"]
        .iter()
        .flat_map(|n| files(&series_dir(n)))
        .collect();
    let values = patient_values(&all);
    assert!(!values.is_empty(), "the MR series carries a PatientID and a birth date");
    log_has_none(&app, &values);
}

#[tokio::test]
async fn associations_within_the_quiet_period_make_one_series_and_duplicates_change_nothing() {
    let Some(store) = dcmtk("storescu") else { return };
    let app = spawn_pacs("quiet", &dicom_config(4, "")).await;
    let mr = files(&series_dir("mr_siemens_t1_sag_35sl"));
    // Three associations, one after the other, each with a third of the series.
    for chunk in mr.chunks(12) {
        let paths: Vec<&std::path::Path> = chunk.iter().map(|p| p.as_path()).collect();
        let out = storescu(&store, &app, &paths);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    // The first third again, within the same quiet period: the same bytes, nothing new.
    let again: Vec<&std::path::Path> = mr[..12].iter().map(|p| p.as_path()).collect();
    assert!(storescu(&store, &app, &again).status.success());
    let series = wait_series(&app, 1, Duration::from_secs(60)).await;
    assert_eq!(series.len(), 1, "three associations, one series: {series:?}");
    assert_eq!(series[0]["instances"], 35);
    assert_eq!(series[0]["revision"], 1);
    let volume: serde_json::Value = app
        .get(&format!("/v1/volumes/{}", series[0]["volume_id"].as_str().unwrap()))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(volume["shape"][2], 35, "{volume}");

    // After the close: the same instance again changes nothing; a changed one opens revision 2,
    // which holds the whole series.
    assert!(storescu(&store, &app, &again[..1]).status.success());
    tokio::time::sleep(Duration::from_secs(5)).await;
    assert_eq!(series_len(&app).await, 1, "a duplicate opens no revision");
    let Some(modify) = dcmtk("dcmodify") else { return };
    let changed = app.dir.join("changed.dcm");
    std::fs::copy(&mr[0], &changed).unwrap();
    let st = Command::new(modify).args(["-nb", "-m", "(0028,1050)=123"]).arg(&changed).status().unwrap();
    assert!(st.success());
    assert!(storescu(&store, &app, &[&changed]).status.success());
    let series = wait_series(&app, 2, Duration::from_secs(60)).await;
    assert_eq!(series[0]["revision"], 2, "{series:?}");
    assert_eq!(series[0]["instances"], 1, "one instance arrived into revision 2");
    let volume: serde_json::Value = app
        .get(&format!("/v1/volumes/{}", series[0]["volume_id"].as_str().unwrap()))
        .await
        .json()
        .await
        .unwrap();
    assert_eq!(volume["shape"][2], 35, "revision 2 is the whole series: {volume}");
}

/// One C-ECHO-RQ with `message_id` by a dicom-ul client: the response's (MessageIDBeingRespondedTo,
/// CommandField, Status).
async fn echo_answered_to(app: &crate::helpers::TestApp, message_id: u16) -> (u16, u16, u16) {
    use dicom_core::{dicom_value, DataElement, VR};
    use dicom_dictionary_std::tags;
    use dicom_object::InMemDicomObject;
    use dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN;
    use dicom_ul::pdu::{PDataValue, PDataValueType};
    use dicom_ul::Pdu;
    let (host, port) = dimse(app);
    let mut a = dicom_ul::ClientAssociationOptions::new()
        .calling_ae_title(SENDER)
        .called_ae_title(AE)
        .with_abstract_syntax("1.2.840.10008.1.1")
        .establish_async(format!("{host}:{port}"))
        .await
        .unwrap();
    let pc = a.presentation_contexts()[0].id;
    let ts = IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let rq = InMemDicomObject::command_from_element_iter([
        DataElement::new(tags::AFFECTED_SOP_CLASS_UID, VR::UI, dicom_value!(Str, "1.2.840.10008.1.1")),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [0x0030])),
        DataElement::new(tags::MESSAGE_ID, VR::US, dicom_value!(U16, [message_id])),
        DataElement::new(tags::COMMAND_DATA_SET_TYPE, VR::US, dicom_value!(U16, [0x0101])),
    ]);
    let mut data = Vec::new();
    rq.write_dataset_with_ts(&mut data, &ts).unwrap();
    a.send(&Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: pc,
            value_type: PDataValueType::Command,
            is_last: true,
            data,
        }],
    })
    .await
    .unwrap();
    let Pdu::PData { data } = a.receive().await.unwrap() else { panic!("no P-DATA answer") };
    let rsp = InMemDicomObject::read_dataset_with_ts(data[0].data.as_slice(), &ts).unwrap();
    let u = |t| rsp.element(t).unwrap().to_int::<u16>().unwrap();
    let answer = (u(tags::MESSAGE_ID_BEING_RESPONDED_TO), u(tags::COMMAND_FIELD), u(tags::STATUS));
    a.release().await.unwrap();
    answer
}

async fn series_len(app: &crate::helpers::TestApp) -> usize {
    series(app).await.len()
}

#[tokio::test]
async fn unsupported_sop_classes_are_refused_at_negotiation_and_a_bad_data_set_fails_alone() {
    let Some(store) = dcmtk("storescu") else { return };
    let Some(modify) = dcmtk("dcmodify") else { return };
    let app = spawn_pacs("refuse", &dicom_config(QUIET, "")).await;
    // Computed Radiography is not among the SOP classes we take: no presentation context.
    let cr = crate::helpers::data("dicom-series/header_only_dicomdir/77654033/CR1");
    let out = storescu(&store, &app, &[&cr]);
    let text = String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success(), "{text}");
    assert!(
        text.contains("No presentation context") || text.contains("no acceptable presentation context"),
        "{text}"
    );

    // A CT slice without its StudyInstanceUID between two good ones, in one association: it gets a
    // failure status, the others are stored.
    let ct = files(&series_dir("ct_philips_neck_10sl"));
    let bad = app.dir.join("no-study.dcm");
    std::fs::copy(&ct[1], &bad).unwrap();
    let st = Command::new(modify).args(["-nb", "-ea", "(0020,000D)"]).arg(&bad).status().unwrap();
    assert!(st.success());
    // -nh: storescu goes on after an unsuccessful store (its default is to stop there).
    let (host, port) = dimse(&app);
    let out = Command::new(&store)
        .args(["-v", "-nh", "-aet", SENDER, "-aec", AE, host.as_str(), port.as_str()])
        .args([&ct[0], &bad, &ct[2]])
        .output()
        .unwrap();
    let text = String::from_utf8_lossy(&out.stderr).to_string() + &String::from_utf8_lossy(&out.stdout);
    let statuses: Vec<&str> = text.lines().filter(|l| l.contains("Received Store Response")).collect();
    assert_eq!(
        statuses,
        [
            "I: Received Store Response (Success)",
            "I: Received Store Response (Error: CannotUnderstand)",
            "I: Received Store Response (Success)"
        ],
        "{text}"
    );
    let series = wait_series(&app, 1, Duration::from_secs(60)).await;
    assert_eq!(series.len(), 1, "{series:?}");
    assert_eq!(series[0]["instances"], 2, "the two good slices, after the refused one: {series:?}");
}

#[tokio::test]
async fn a_series_open_at_a_restart_is_closed_after_it() {
    let Some(store) = dcmtk("storescu") else { return };
    let dir = crate::helpers::fresh_dir("restart");
    let config = dicom_config(3, "");
    let mut app = spawn_pacs_in(&dir, &config).await;
    let ct = series_dir("ct_philips_neck_10sl");
    assert!(storescu(&store, &app, &[&ct]).status.success());
    // Stopped within the quiet period: the series is open, in the spool and the store only.
    let _ = app.child.kill();
    let _ = app.child.wait();
    let app = spawn_pacs_in(&dir, &config).await;
    let series = wait_series(&app, 1, Duration::from_secs(60)).await;
    assert_eq!(series[0]["state"], "closed", "{series:?}");
    assert_eq!(series[0]["instances"], 10);
    assert!(series[0]["volume_id"].is_string());
}

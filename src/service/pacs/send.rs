//! Sending DICOM objects to a peer: STOW-RS (reqwest, when the peer has a `dicomweb_url`) or a
//! C-STORE SCU association (dicom-ul, when it has `ae_title`/`host`/`port`).

use std::time::Duration;

use dicom_core::{dicom_value, DataElement, VR};
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN;
use dicom_ul::pdu::{PDataValueType, PresentationContextResultReason};
use dicom_ul::{ClientAssociationOptions, Pdu};
use tokio::io::AsyncWriteExt;

use super::config::Peer;
use super::message::{command_pdu, C_STORE_RQ, DATA_SET};
use crate::io::dicom::derived::EXPLICIT_VR_LE;

/// One object to send: its SOP class, SOP instance and Part 10 bytes (Explicit VR Little Endian).
#[derive(Debug, Clone)]
pub struct Outgoing {
    /// SOPClassUID.
    pub sop_class_uid: String,
    /// SOPInstanceUID.
    pub sop_instance_uid: String,
    /// The Part 10 file.
    pub bytes: Vec<u8>,
}

/// Why a delivery failed (it is tried again later).
#[derive(Debug, thiserror::Error)]
pub enum SendError {
    /// The peer could not be reached or answered with an error status.
    #[error("STOW-RS to {url}: {message}")]
    Stow {
        /// Where.
        url: String,
        /// What happened.
        message: String,
    },
    /// The association or a C-STORE failed.
    #[error("C-STORE to {peer}: {message}")]
    Dimse {
        /// Which peer.
        peer: String,
        /// What happened.
        message: String,
    },
    /// The peer has neither side.
    #[error("peer '{0}' has neither a dicomweb_url nor ae_title/host/port")]
    NoWay(String),
}

/// How long one delivery may take.
pub const SEND_TIMEOUT: Duration = Duration::from_secs(120);

/// Send every object to `peer` (DICOMweb when it has a URL, else DIMSE), all or an error.
pub async fn send(peer: &Peer, our_ae: &str, study: &str, objects: &[Outgoing]) -> Result<(), SendError> {
    if let Some(url) = &peer.dicomweb_url {
        return stow(url, study, objects).await;
    }
    match (&peer.ae_title, &peer.host, peer.port) {
        (Some(ae), Some(host), Some(port)) => c_store(&peer.name, our_ae, ae, host, port, objects).await,
        _ => Err(SendError::NoWay(peer.name.clone())),
    }
}

async fn stow(base: &str, study: &str, objects: &[Outgoing]) -> Result<(), SendError> {
    let url = format!("{}/studies/{study}", base.trim_end_matches('/'));
    let err = |message: String| SendError::Stow { url: url.clone(), message };
    let boundary = format!("atlasmorph-{}", uuid::Uuid::new_v4().simple());
    let mut body = Vec::new();
    for o in objects {
        body.extend_from_slice(format!("--{boundary}\r\nContent-Type: application/dicom\r\n\r\n").as_bytes());
        body.extend_from_slice(&o.bytes);
        body.extend_from_slice(b"\r\n");
    }
    body.extend_from_slice(format!("--{boundary}--\r\n").as_bytes());
    crate::service::jobs::callback_tls::install_crypto_provider();
    let client = reqwest::Client::builder().timeout(SEND_TIMEOUT).build().map_err(|e| err(e.to_string()))?;
    let r = client
        .post(&url)
        .header("content-type", format!("multipart/related; type=\"application/dicom\"; boundary={boundary}"))
        .header("accept", "application/dicom+json")
        .body(body)
        .send()
        .await
        .map_err(|e| err(e.to_string()))?;
    let status = r.status();
    let text = r.text().await.unwrap_or_default();
    if status != reqwest::StatusCode::OK {
        return Err(err(format!("HTTP {status}: {}", text.chars().take(300).collect::<String>())));
    }
    // The peer's count of stored instances must be ours (a 200 without them is not a delivery).
    let stored = serde_json::from_str::<serde_json::Value>(&text)
        .ok()
        .and_then(|v| v["00081199"]["Value"].as_array().map(Vec::len))
        .unwrap_or(0);
    if stored != objects.len() {
        return Err(err(format!("{stored} of {} instances acknowledged", objects.len())));
    }
    Ok(())
}

async fn c_store(
    peer: &str,
    our_ae: &str,
    their_ae: &str,
    host: &str,
    port: u16,
    objects: &[Outgoing],
) -> Result<(), SendError> {
    let err = |message: String| SendError::Dimse { peer: peer.to_string(), message };
    let mut options = ClientAssociationOptions::new()
        .calling_ae_title(our_ae.to_string())
        .called_ae_title(their_ae.to_string())
        .read_timeout(SEND_TIMEOUT)
        .write_timeout(SEND_TIMEOUT)
        .connection_timeout(Duration::from_secs(10));
    let mut classes: Vec<&str> = objects.iter().map(|o| o.sop_class_uid.as_str()).collect();
    classes.sort_unstable();
    classes.dedup();
    for c in &classes {
        options = options.with_presentation_context(c.to_string(), vec![EXPLICIT_VR_LE.to_string()]);
    }
    let mut association = options
        .establish_async(format!("{host}:{port}"))
        .await
        .map_err(|e| err(format!("association: {e}")))?;
    let mut outcome = Ok(());
    for (n, o) in objects.iter().enumerate() {
        if let Err(e) = store_one(&mut association, o, (n + 1) as u16).await {
            outcome = Err(err(e));
            break;
        }
    }
    match outcome {
        Ok(()) => {
            let _ = association.release().await;
            Ok(())
        }
        Err(e) => {
            let _ = association.abort().await;
            Err(e)
        }
    }
}

async fn store_one(
    association: &mut dicom_ul::association::client::AsyncClientAssociation<tokio::net::TcpStream>,
    o: &Outgoing,
    message_id: u16,
) -> Result<(), String> {
    let pc = association
        .presentation_contexts()
        .iter()
        .find(|pc| {
            pc.abstract_syntax == o.sop_class_uid && pc.reason == PresentationContextResultReason::Acceptance
        })
        .map(|pc| pc.id)
        .ok_or_else(|| format!("the peer accepted no presentation context for {}", o.sop_class_uid))?;
    let command = InMemDicomObject::command_from_element_iter([
        DataElement::new(tags::AFFECTED_SOP_CLASS_UID, VR::UI, dicom_value!(Str, o.sop_class_uid.as_str())),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [C_STORE_RQ])),
        DataElement::new(tags::MESSAGE_ID, VR::US, dicom_value!(U16, [message_id])),
        DataElement::new(tags::PRIORITY, VR::US, dicom_value!(U16, [0x0000])),
        DataElement::new(tags::COMMAND_DATA_SET_TYPE, VR::US, dicom_value!(U16, [DATA_SET])),
        DataElement::new(
            tags::AFFECTED_SOP_INSTANCE_UID,
            VR::UI,
            dicom_value!(Str, o.sop_instance_uid.as_str()),
        ),
    ]);
    association.send(&command_pdu(pc, &command)).await.map_err(|e| e.to_string())?;
    // The data set: the Part 10 bytes after the preamble, magic and file meta group.
    let dataset = dataset_of(&o.bytes).ok_or("not a Part 10 file")?;
    {
        let mut writer = association.send_pdata(pc);
        writer.write_all(dataset).await.map_err(|e| e.to_string())?;
        writer.finish().await.map_err(|e| e.to_string())?;
    }
    match association.receive().await.map_err(|e| e.to_string())? {
        Pdu::PData { data } => {
            let rsp =
                data.iter().find(|d| d.value_type == PDataValueType::Command).ok_or("no response command")?;
            let obj = InMemDicomObject::read_dataset_with_ts(
                rsp.data.as_slice(),
                &IMPLICIT_VR_LITTLE_ENDIAN.erased(),
            )
            .map_err(|e| e.to_string())?;
            let status =
                obj.element(tags::STATUS).ok().and_then(|e| e.to_int::<u16>().ok()).ok_or("no status")?;
            // Success, or a warning (0xB000–0xBFFF: stored with coercion).
            if status == 0 || (0xB000..=0xBFFF).contains(&status) {
                Ok(())
            } else {
                Err(format!("C-STORE status {status:#06X}"))
            }
        }
        other => Err(format!("unexpected {}", other.short_description())),
    }
}

/// The data set of a Part 10 file: after the 128-byte preamble, `DICM` and the group 0002
/// elements (explicit VR little endian; their group length says where they end).
pub fn dataset_of(bytes: &[u8]) -> Option<&[u8]> {
    if bytes.get(128..132)? != b"DICM" {
        return None;
    }
    // (0002,0000) UL, 4 bytes: the length of the rest of the group.
    let head = bytes.get(132..144)?;
    if head[..4] != [0x02, 0x00, 0x00, 0x00] || &head[4..6] != b"UL" {
        return None;
    }
    let len = u32::from_le_bytes(head[8..12].try_into().ok()?) as usize;
    bytes.get(144 + len..)
}

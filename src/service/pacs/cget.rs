//! Retrieval by C-GET (PS3.4 C.4.3) from a peer without DICOMweb: one association with the Study
//! Root GET model and, for each image storage SOP class we take in, a presentation context on
//! which we take the SCP role (SCU/SCP role selection), so the peer sends the series back as C-STORE
//! sub-operations on the same association. Each instance is written to `dir` as a Part 10 file as
//! its fragments arrive, under `limit` bytes in all, and answered 0x0000.

use std::path::Path;
use std::time::Duration;

use dicom_core::{dicom_value, DataElement, PrimitiveValue, VR};
use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::entries::{EXPLICIT_VR_LITTLE_ENDIAN, IMPLICIT_VR_LITTLE_ENDIAN};
use dicom_ul::pdu::{PDataValue, PDataValueType, PresentationContextResultReason};
use dicom_ul::{ClientAssociationOptions, Pdu};
use tokio::io::AsyncWriteExt;

use super::message::{
    command_pdu, part10_head, response_pdu, C_GET_RQ, C_GET_RSP, C_STORE_RQ, C_STORE_RSP, DATA_SET,
};
use crate::io::dicom::syntaxes::{DECODED_TRANSFER_SYNTAXES, IMAGE_STORAGE_SOP_CLASSES};

/// Study Root Query/Retrieve Information Model – GET.
pub const STUDY_ROOT_GET: &str = "1.2.840.10008.5.1.4.1.2.2.3";
/// How long the peer may stay silent during a retrieval.
pub const CGET_IDLE: Duration = Duration::from_secs(120);

/// Why a C-GET failed.
#[derive(Debug, thiserror::Error)]
pub enum CGetError {
    /// The association or the exchange failed.
    #[error("C-GET from {peer}: {message}")]
    Failed {
        /// The peer.
        peer: String,
        /// What happened.
        message: String,
    },
    /// More bytes than the limit.
    #[error("the series is over {limit} bytes")]
    TooLarge {
        /// Bytes.
        limit: u64,
    },
}

const PENDING: [u16; 2] = [0xFF00, 0xFF01];

/// Fetch the series into `dir`; the number of instances and their bytes.
#[allow(clippy::too_many_arguments)]
pub async fn c_get(
    peer: &str,
    (our_ae, their_ae): (&str, &str),
    (host, port): (&str, u16),
    study: &str,
    series: &str,
    dir: &Path,
    limit: u64,
) -> Result<(usize, u64), CGetError> {
    let fail = |message: String| CGetError::Failed { peer: peer.to_string(), message };
    let syntaxes: Vec<&str> = DECODED_TRANSFER_SYNTAXES.iter().map(|(u, _)| *u).collect();
    let mut options = ClientAssociationOptions::new()
        .calling_ae_title(our_ae.to_string())
        .called_ae_title(their_ae.to_string())
        .read_timeout(CGET_IDLE)
        .write_timeout(CGET_IDLE)
        .connection_timeout(Duration::from_secs(10))
        .with_presentation_context(
            STUDY_ROOT_GET,
            vec![EXPLICIT_VR_LITTLE_ENDIAN.uid(), IMPLICIT_VR_LITTLE_ENDIAN.uid()],
        );
    for (class, _) in IMAGE_STORAGE_SOP_CLASSES {
        options = options
            .with_presentation_context(class, syntaxes.clone())
            .with_role_selection(class, false, true);
    }
    let mut a = options
        .establish_async(format!("{host}:{port}"))
        .await
        .map_err(|e| fail(format!("association: {e}")))?;
    let get_pc = a
        .presentation_contexts()
        .iter()
        .find(|pc| {
            pc.abstract_syntax == STUDY_ROOT_GET && pc.reason == PresentationContextResultReason::Acceptance
        })
        .map(|pc| (pc.id, pc.transfer_syntax.clone()))
        .ok_or_else(|| fail("the peer does not take the Study Root GET model".into()))?;
    let rq = InMemDicomObject::command_from_element_iter([
        DataElement::new(tags::AFFECTED_SOP_CLASS_UID, VR::UI, dicom_value!(Str, STUDY_ROOT_GET)),
        DataElement::new(tags::COMMAND_FIELD, VR::US, dicom_value!(U16, [C_GET_RQ])),
        DataElement::new(tags::MESSAGE_ID, VR::US, dicom_value!(U16, [1])),
        DataElement::new(tags::PRIORITY, VR::US, dicom_value!(U16, [0])),
        DataElement::new(tags::COMMAND_DATA_SET_TYPE, VR::US, dicom_value!(U16, [DATA_SET])),
    ]);
    let identifier = InMemDicomObject::from_element_iter([
        DataElement::new(tags::QUERY_RETRIEVE_LEVEL, VR::CS, PrimitiveValue::from("SERIES")),
        DataElement::new(tags::STUDY_INSTANCE_UID, VR::UI, PrimitiveValue::from(study)),
        DataElement::new(tags::SERIES_INSTANCE_UID, VR::UI, PrimitiveValue::from(series)),
    ]);
    let ts = dicom_transfer_syntax_registry::TransferSyntaxRegistry
        .get(get_pc.1.trim_end_matches(['\0', ' ']))
        .ok_or_else(|| fail("unknown transfer syntax".into()))?;
    let mut id_bytes = Vec::new();
    identifier.write_dataset_with_ts(&mut id_bytes, ts).map_err(|e| fail(e.to_string()))?;
    a.send(&command_pdu(get_pc.0, &rq)).await.map_err(|e| fail(e.to_string()))?;
    a.send(&Pdu::PData {
        data: vec![PDataValue {
            presentation_context_id: get_pc.0,
            value_type: PDataValueType::Data,
            is_last: true,
            data: id_bytes,
        }],
    })
    .await
    .map_err(|e| fail(e.to_string()))?;
    let result = receive_sub_operations(&mut a, dir, limit).await;
    match result {
        Ok(done) => {
            let _ = a.release().await;
            Ok(done)
        }
        Err(Err(e)) => {
            let _ = a.abort().await;
            Err(e)
        }
        Err(Ok(message)) => {
            let _ = a.abort().await;
            Err(fail(message))
        }
    }
}

use dicom_transfer_syntax_registry::TransferSyntaxIndex as _;

struct Arriving {
    file: tokio::io::BufWriter<tokio::fs::File>,
    pc: u8,
    message_id: u16,
    class: String,
    instance: String,
}

/// The C-STORE sub-operations until the final C-GET-RSP: Ok((instances, bytes)); Err(Ok(text))
/// for a protocol failure, Err(Err(e)) for the limit.
async fn receive_sub_operations(
    a: &mut dicom_ul::association::client::AsyncClientAssociation<tokio::net::TcpStream>,
    dir: &Path,
    limit: u64,
) -> Result<(usize, u64), Result<String, CGetError>> {
    let ts = IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let mut command = Vec::new();
    let mut arriving: Option<Arriving> = None;
    let (mut n, mut bytes) = (0usize, 0u64);
    loop {
        let pdu = a.receive().await.map_err(|e| Ok(e.to_string()))?;
        let Pdu::PData { data } = pdu else {
            return Err(Ok(format!("unexpected {}", pdu.short_description())));
        };
        for pv in data {
            match pv.value_type {
                PDataValueType::Command => {
                    command.extend_from_slice(&pv.data);
                    if !pv.is_last {
                        continue;
                    }
                    let cmd = InMemDicomObject::read_dataset_with_ts(command.as_slice(), &ts)
                        .map_err(|e| Ok(e.to_string()))?;
                    command.clear();
                    let u = |t| cmd.element(t).ok().and_then(|e| e.to_int::<u16>().ok());
                    let s = |t| {
                        cmd.element(t).ok().and_then(|e| {
                            e.to_str().ok().map(|v| v.trim_end_matches(['\0', ' ']).to_string())
                        })
                    };
                    match u(tags::COMMAND_FIELD) {
                        Some(C_GET_RSP) => {
                            let status = u(tags::STATUS).unwrap_or(0xC000);
                            if PENDING.contains(&status) {
                                continue;
                            }
                            if status != 0 && !(0xB000..=0xBFFF).contains(&status) {
                                return Err(Ok(format!("C-GET status {status:#06X}")));
                            }
                            return Ok((n, bytes));
                        }
                        Some(C_STORE_RQ) => {
                            let class = s(tags::AFFECTED_SOP_CLASS_UID).unwrap_or_default();
                            let instance = s(tags::AFFECTED_SOP_INSTANCE_UID).unwrap_or_default();
                            let pc_ts = a
                                .presentation_contexts()
                                .iter()
                                .find(|p| p.id == pv.presentation_context_id)
                                .map(|p| p.transfer_syntax.trim_end_matches(['\0', ' ']).to_string())
                                .ok_or_else(|| {
                                    Ok("a sub-operation on an unknown presentation context".to_string())
                                })?;
                            let path = dir.join(format!("part-{n:06}.dcm"));
                            let mut file = tokio::io::BufWriter::new(
                                tokio::fs::File::create(&path).await.map_err(|e| Ok(e.to_string()))?,
                            );
                            let head = part10_head(&class, &instance, &pc_ts).map_err(Ok)?;
                            file.write_all(&head).await.map_err(|e| Ok(e.to_string()))?;
                            arriving = Some(Arriving {
                                file,
                                pc: pv.presentation_context_id,
                                message_id: u(tags::MESSAGE_ID).unwrap_or(0),
                                class,
                                instance,
                            });
                        }
                        other => return Err(Ok(format!("unexpected command {other:?}"))),
                    }
                }
                PDataValueType::Data => {
                    let Some(arr) = arriving.as_mut() else {
                        return Err(Ok("a data set without a C-STORE-RQ".into()));
                    };
                    bytes += pv.data.len() as u64;
                    if bytes > limit {
                        return Err(Err(CGetError::TooLarge { limit }));
                    }
                    arr.file.write_all(&pv.data).await.map_err(|e| Ok(e.to_string()))?;
                    if pv.is_last {
                        let Some(mut arr) = arriving.take() else { continue };
                        arr.file.flush().await.map_err(|e| Ok(e.to_string()))?;
                        n += 1;
                        let rsp = response_pdu(
                            arr.pc,
                            C_STORE_RSP,
                            arr.message_id,
                            &arr.class,
                            Some(&arr.instance),
                            0,
                        );
                        a.send(&rsp).await.map_err(|e| Ok(e.to_string()))?;
                    }
                }
            }
        }
    }
}

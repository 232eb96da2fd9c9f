//! The DIMSE listener (dicom-ul, async): C-ECHO and C-STORE as an SCP, in the `serve` process when
//! `[dicom] listen` is set.
//!
//! - Negotiation: the presentation contexts of [`IMAGE_STORAGE_SOP_CLASSES`] and Verification, with
//!   the transfer syntaxes `io::dicom` decodes ([`DECODED_TRANSFER_SYNTAXES`]); any other abstract
//!   or transfer syntax is refused there, so the sender transcodes. The called AE title must be
//!   ours and the calling one in `allowed_calling_aes` (when not empty), else A-ASSOCIATE-RJ.
//! - At most `max_associations` at once (more: A-ASSOCIATE-RJ, transient, local limit exceeded);
//!   an association without a PDU for `association_idle_seconds` is aborted; PDUs of at most
//!   `max_pdu_bytes`.
//! - Each instance is written to the spool as it arrives (never held whole in memory; at most
//!   `max_body_bytes`) and answered when its last fragment is in: 0x0000, or a failure status
//!   ([`super::receive::Refusal::dimse_status`]) with the association kept open.

use std::sync::Arc;
use std::time::Duration;

use dicom_dictionary_std::tags;
use dicom_object::InMemDicomObject;
use dicom_transfer_syntax_registry::entries::IMPLICIT_VR_LITTLE_ENDIAN;
use dicom_ul::association::server::{AccessControl, DefaultNegotiation, ServerAssociationOptions};
use dicom_ul::association::AsyncServerAssociation;
use dicom_ul::pdu::{
    AssociationRJ, AssociationRJResult, AssociationRJServiceProviderPresentationReason,
    AssociationRJServiceUserReason, AssociationRJSource, PDataValue, PDataValueType, UserIdentity,
};
use dicom_ul::Pdu;
use tokio::io::AsyncWriteExt;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, Semaphore};

use super::message::{part10_head, response_pdu, C_ECHO_RQ, C_ECHO_RSP, C_STORE_RQ, C_STORE_RSP};
use super::receive::{receive, Expected, Sender, STATUS_CANNOT_UNDERSTAND, STATUS_OUT_OF_RESOURCES};
use crate::io::dicom::syntaxes::{
    DECODED_TRANSFER_SYNTAXES, IMAGE_STORAGE_SOP_CLASSES, VERIFICATION_SOP_CLASS,
};
use crate::service::store::Via;
use crate::service::AppState;

/// Most bytes of one command set (a C-STORE-RQ is a few hundred).
pub const MAX_COMMAND_BYTES: usize = 64 << 10;

/// The called AE must be ours; the calling one in the allow-list (when there is one).
#[derive(Debug, Clone)]
struct AllowList(Vec<String>);

impl AccessControl for AllowList {
    fn check_access(
        &self,
        this_ae_title: &str,
        calling_ae_title: &str,
        called_ae_title: &str,
        _user_identity: Option<&UserIdentity>,
    ) -> Result<(), AssociationRJServiceUserReason> {
        if called_ae_title.trim() != this_ae_title.trim() {
            return Err(AssociationRJServiceUserReason::CalledAETitleNotRecognized);
        }
        if !self.0.is_empty() && !self.0.iter().any(|a| a == calling_ae_title.trim()) {
            return Err(AssociationRJServiceUserReason::CallingAETitleNotRecognized);
        }
        Ok(())
    }
}

type Options = ServerAssociationOptions<'static, AllowList, DefaultNegotiation>;

fn options(state: &AppState) -> Options {
    let c = &state.intake.config;
    let idle = Duration::from_secs(c.association_idle_seconds);
    let mut o = ServerAssociationOptions::new()
        .ae_access_control(AllowList(c.allowed_calling_aes.clone()))
        .ae_title(c.ae_title.clone())
        .max_pdu_length(c.max_pdu_bytes)
        .strict(false)
        .read_timeout(idle)
        .write_timeout(idle)
        .with_abstract_syntax(VERIFICATION_SOP_CLASS);
    for (uid, _) in IMAGE_STORAGE_SOP_CLASSES {
        o = o.with_abstract_syntax(uid);
    }
    for (uid, _) in DECODED_TRANSFER_SYNTAXES {
        o = o.with_transfer_syntax(uid);
    }
    o
}

/// Bind the listener of `[dicom] listen` (none when it is empty).
pub async fn bind(state: &AppState) -> std::io::Result<Option<TcpListener>> {
    let addr = &state.intake.config.listen;
    if addr.is_empty() {
        return Ok(None);
    }
    TcpListener::bind(addr).await.map(Some)
}

/// Serve associations on `listener` until `stop` turns true.
pub fn spawn(
    state: AppState,
    listener: TcpListener,
    mut stop: watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    let options = Arc::new(options(&state));
    let slots = Arc::new(Semaphore::new(state.intake.config.max_associations.min(10_000) as usize));
    tokio::spawn(async move {
        loop {
            let accepted = tokio::select! {
                a = listener.accept() => a,
                _ = stop.wait_for(|s| *s) => return,
            };
            let (socket, peer) = match accepted {
                Ok(a) => a,
                Err(e) => {
                    tracing::warn!(error = %e, "DICOM listener: accept failed");
                    tokio::time::sleep(Duration::from_millis(100)).await;
                    continue;
                }
            };
            let Ok(permit) = slots.clone().try_acquire_owned() else {
                tracing::warn!(%peer, "DICOM association rejected: max_associations reached");
                tokio::spawn(reject_busy(socket));
                continue;
            };
            let (state, options) = (state.clone(), options.clone());
            tokio::spawn(async move {
                let _permit = permit;
                match options.establish_async(socket).await {
                    Ok(association) => {
                        let calling = dicom_ul::association::Association::peer_ae_title(&association)
                            .trim()
                            .to_string();
                        tracing::info!(%peer, calling_ae = %calling, "DICOM association accepted");
                        let stored = serve(&state, association, calling.clone()).await;
                        tracing::info!(%peer, calling_ae = %calling, instances = stored, "DICOM association ended");
                    }
                    Err(e) => tracing::info!(%peer, error = %e, "DICOM association not established"),
                }
            });
        }
    })
}

/// Answer an association request with A-ASSOCIATE-RJ (transient, local limit exceeded).
async fn reject_busy(mut socket: TcpStream) {
    let rj = Pdu::AssociationRJ(AssociationRJ {
        result: AssociationRJResult::Transient,
        source: AssociationRJSource::ServiceProviderPresentation(
            AssociationRJServiceProviderPresentationReason::LocalLimitExceeded,
        ),
    });
    let mut bytes = Vec::new();
    if dicom_ul::write_pdu(&mut bytes, &rj).is_ok() {
        let _ = tokio::time::timeout(Duration::from_secs(5), socket.write_all(&bytes)).await;
    }
    let _ = socket.shutdown().await;
}

/// An instance being received.
struct Incoming {
    message_id: u16,
    context: u8,
    sop_class_uid: String,
    sop_instance_uid: String,
    path: std::path::PathBuf,
    file: Option<tokio::io::BufWriter<tokio::fs::File>>,
    bytes: u64,
    failed: Option<u16>,
}

/// Serve one association's DIMSE messages; the instances it stored.
async fn serve(state: &AppState, mut association: AsyncServerAssociation<TcpStream>, calling: String) -> u64 {
    let sender =
        Sender { tenant: state.intake.config.tenant.clone(), via: Via::Dimse, calling_ae: Some(calling) };
    let mut command_bytes: Vec<u8> = Vec::new();
    let mut incoming: Option<Incoming> = None;
    let mut stored = 0u64;
    loop {
        let pdu = match association.receive().await {
            Ok(p) => p,
            Err(e) => {
                tracing::info!(error = %e, "DICOM association closed without release");
                break;
            }
        };
        match pdu {
            Pdu::PData { data } => {
                for pv in data {
                    let step = match pv.value_type {
                        PDataValueType::Command => {
                            on_command(state, &association, &mut command_bytes, &mut incoming, pv).await
                        }
                        PDataValueType::Data => on_data(state, &sender, &mut incoming, pv, &mut stored).await,
                    };
                    match step {
                        Step::Continue => {}
                        Step::Reply(pdu) => {
                            if let Err(e) = association.send(&pdu).await {
                                tracing::info!(error = %e, "DICOM response not sent");
                                discard(incoming.take()).await;
                                return stored;
                            }
                        }
                        Step::Abort(why) => {
                            tracing::warn!(reason = why, "DICOM association aborted");
                            discard(incoming.take()).await;
                            let _ = association.abort().await;
                            return stored;
                        }
                    }
                }
            }
            Pdu::ReleaseRQ => {
                let _ = association.send(&Pdu::ReleaseRP).await;
                break;
            }
            Pdu::AbortRQ { .. } => break,
            other => {
                tracing::warn!(pdu = %other.short_description(), "DICOM association: unexpected PDU");
                let _ = association.abort().await;
                discard(incoming.take()).await;
                return stored;
            }
        }
    }
    discard(incoming.take()).await;
    stored
}

enum Step {
    Continue,
    Reply(Pdu),
    Abort(&'static str),
}

async fn discard(incoming: Option<Incoming>) {
    if let Some(i) = incoming {
        drop(i.file);
        let _ = tokio::fs::remove_file(&i.path).await;
    }
}

async fn on_command(
    state: &AppState,
    association: &AsyncServerAssociation<TcpStream>,
    buffer: &mut Vec<u8>,
    incoming: &mut Option<Incoming>,
    pv: PDataValue,
) -> Step {
    if buffer.len() + pv.data.len() > MAX_COMMAND_BYTES {
        return Step::Abort("command set over 64 KiB");
    }
    buffer.extend_from_slice(&pv.data);
    if !pv.is_last {
        return Step::Continue;
    }
    let ts = IMPLICIT_VR_LITTLE_ENDIAN.erased();
    let parsed = InMemDicomObject::read_dataset_with_ts(buffer.as_slice(), &ts);
    buffer.clear();
    let Ok(cmd) = parsed else { return Step::Abort("unreadable command set") };
    let u16_of = |tag| cmd.element(tag).ok().and_then(|e| e.to_int::<u16>().ok());
    let text_of = |tag| {
        cmd.element(tag).ok().and_then(|e| {
            e.to_str().ok().map(|s| s.trim_matches(|c: char| c == '\0' || c == ' ').to_string())
        })
    };
    let Some(field) = u16_of(tags::COMMAND_FIELD) else { return Step::Abort("command without CommandField") };
    let message_id = u16_of(tags::MESSAGE_ID).unwrap_or(0);
    match field {
        C_ECHO_RQ => Step::Reply(response_pdu(
            pv.presentation_context_id,
            C_ECHO_RSP,
            message_id,
            VERIFICATION_SOP_CLASS,
            None,
            0,
        )),
        C_STORE_RQ => {
            if incoming.is_some() {
                return Step::Abort("a second C-STORE-RQ before the first one's data set");
            }
            let sop_class_uid = text_of(tags::AFFECTED_SOP_CLASS_UID).unwrap_or_default();
            let sop_instance_uid = text_of(tags::AFFECTED_SOP_INSTANCE_UID).unwrap_or_default();
            let ts = association
                .presentation_contexts()
                .iter()
                .find(|pc| pc.id == pv.presentation_context_id)
                .map(|pc| pc.transfer_syntax.trim_end_matches(['\0', ' ']).to_string());
            let path = state.intake.spool.incoming();
            let mut inc = Incoming {
                message_id,
                context: pv.presentation_context_id,
                sop_class_uid: sop_class_uid.clone(),
                sop_instance_uid: sop_instance_uid.clone(),
                path: path.clone(),
                file: None,
                bytes: 0,
                failed: None,
            };
            match ts.map(|ts| part10_head(&sop_class_uid, &sop_instance_uid, &ts)) {
                Some(Ok(head)) => match create_with(&path, &head).await {
                    Ok(f) => inc.file = Some(f),
                    Err(_) => inc.failed = Some(STATUS_OUT_OF_RESOURCES),
                },
                _ => inc.failed = Some(STATUS_CANNOT_UNDERSTAND),
            }
            *incoming = Some(inc);
            Step::Continue
        }
        _ => Step::Abort("a DIMSE command other than C-ECHO and C-STORE"),
    }
}

/// A spool file for an arriving instance, its Part 10 head written.
async fn create_with(
    path: &std::path::Path,
    head: &[u8],
) -> std::io::Result<tokio::io::BufWriter<tokio::fs::File>> {
    let mut f = tokio::io::BufWriter::with_capacity(1 << 16, tokio::fs::File::create(path).await?);
    f.write_all(head).await?;
    Ok(f)
}

async fn on_data(
    state: &AppState,
    sender: &Sender,
    incoming: &mut Option<Incoming>,
    pv: PDataValue,
    stored: &mut u64,
) -> Step {
    let Some(inc) = incoming.as_mut() else { return Step::Abort("a data set without a C-STORE-RQ") };
    if inc.failed.is_none() {
        inc.bytes += pv.data.len() as u64;
        if inc.bytes > state.config.max_body_bytes {
            inc.failed = Some(STATUS_OUT_OF_RESOURCES);
        } else if let Some(f) = inc.file.as_mut() {
            if f.write_all(&pv.data).await.is_err() {
                inc.failed = Some(STATUS_OUT_OF_RESOURCES);
            }
        }
    }
    if !pv.is_last {
        return Step::Continue;
    }
    let Some(mut inc) = incoming.take() else { return Step::Continue };
    let mut status = inc.failed;
    if let Some(mut f) = inc.file.take() {
        if status.is_none() && f.flush().await.is_err() {
            status = Some(STATUS_OUT_OF_RESOURCES);
        }
    }
    let status = match status {
        Some(s) => {
            let _ = tokio::fs::remove_file(&inc.path).await;
            s
        }
        None => {
            let expected =
                Expected { sop_instance_uid: Some(inc.sop_instance_uid.clone()), study_instance_uid: None };
            match receive(&state.intake, state.repo.as_ref(), sender, &inc.path, &expected).await {
                Ok((r, _)) => {
                    if !r.duplicate {
                        *stored += 1;
                    }
                    0
                }
                Err(e) => {
                    tracing::warn!(error = %e, status = format!("{:#06X}", e.dimse_status()), "C-STORE refused");
                    e.dimse_status()
                }
            }
        }
    };
    Step::Reply(response_pdu(
        inc.context,
        C_STORE_RSP,
        inc.message_id,
        &inc.sop_class_uid,
        Some(&inc.sop_instance_uid),
        status,
    ))
}

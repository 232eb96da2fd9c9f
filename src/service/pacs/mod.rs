//! The PACS side of the service (issue 11): DICOM in by DIMSE C-STORE ([`dimse`]) and DICOMweb
//! STOW-RS (`routes::dicomweb`), both through one intake ([`receive`]) into this node's spool
//! ([`spool`]); series closed after a quiet period and made volumes, then routed to jobs by the
//! `[dicom]` rules ([`completion`], [`config`]). `docs/dicom-conformance.md` is the conformance
//! statement.
//!
//! What is stored: each instance's file in the spool and a row per instance and per series
//! revision in the store; a volume per closed revision. Patient attributes are kept only as the
//! series' pass-through ([`crate::io::dicom::identity::PatientStudy`]), which no log line prints.

pub mod cget;
pub mod completion;
pub mod config;
pub mod dimse;
pub mod export;
pub mod message;
pub mod receive;
pub mod send;
pub mod spool;

use std::path::Path;

use config::{CompiledRoute, DicomConfig};
use spool::{Spool, SpoolError};

/// What the intake needs, made once per process from `[dicom]`.
#[derive(Debug, Clone)]
pub struct Intake {
    /// This node's spool.
    pub spool: Spool,
    /// This node's id (the series it spools are its to close).
    pub node: String,
    /// The routing rules, compiled.
    pub routes: Vec<CompiledRoute>,
    /// `[dicom]`.
    pub config: DicomConfig,
}

/// Why the intake could not be set up.
#[derive(Debug, thiserror::Error)]
pub enum IntakeError {
    /// The spool folder.
    #[error(transparent)]
    Spool(#[from] SpoolError),
    /// `[dicom]` itself.
    #[error(transparent)]
    Config(#[from] config::DicomConfigError),
}

impl Intake {
    /// The intake of a data folder under `[dicom]`.
    pub fn open(data_dir: &Path, config: &DicomConfig) -> Result<Self, IntakeError> {
        Ok(Self {
            spool: Spool::open(data_dir)?,
            node: spool::node_id(data_dir)?,
            routes: config.compile()?,
            config: config.clone(),
        })
    }
}

//! The built-in `demo-tongue` atlas: the embedded tongue FE mesh (with its muscles) and the MR-like
//! image the demo synthesises around it, prepared once per store at start-up.

use std::sync::atomic::Ordering;

use super::routes::atlases::Prepared;
use super::routes::volumes::blocking;
use super::store::AtlasRecord;
use super::upload::ScratchDir;
use super::AppState;
use crate::registration::params::Preset;
use crate::service::error::{ApiError, ApiResult};

/// Id of the built-in atlas.
pub const DEMO_ATLAS_ID: &str = "demo-tongue";

/// Make sure the built-in atlas is stored; then mark the service ready.
pub async fn ensure_demo_atlas(state: &AppState) -> ApiResult<()> {
    if let Some(a) = state.repo.atlas("*", DEMO_ATLAS_ID).await? {
        // Stores from before the muscle file was kept are prepared again.
        let complete = state.blobs.local_path(&a.image_key()).await?.is_some()
            && state.blobs.local_path(&a.mesh_key()).await?.is_some()
            && a.info.has_fibres
            && state.blobs.local_path(&a.muscles_key()).await?.is_some();
        if complete && a.info.nodes > 0 {
            state.ready.store(true, Ordering::Relaxed);
            return Ok(());
        }
    }
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let dir = scratch.0.clone();
    let prepared = blocking(move || {
        let atlas = crate::demo::demo_atlas().map_err(|e| ApiError::Internal(e.to_string()))?;
        let mut mesh = atlas.mesh.clone();
        // The FE boundary node sets (mandible contact, base), carried to every job's mesh.
        crate::fe::boundary::ensure_fixed_node_sets(
            &mut mesh,
            &crate::fe::Axes::default(),
            &Default::default(),
        );
        Prepared::write(&dir, atlas.image, Some(atlas.mask), mesh, Some(crate::demo::TONGUE_MUSCLES_JSON))
    })
    .await?;
    let info = prepared.info(
        DEMO_ATLAS_ID,
        "Demo tongue (ArtiSynth/ICP hexahedral FE mesh, synthetic MR-like image)".into(),
        "The tongue FE mesh of assets/tongue (21 muscles, fibres) in a synthesised MR-like atlas image at 1 mm; \
         see assets/tongue/LICENSE-ArtiSynth-Models.md for its licence and citations."
            .into(),
        Preset::Tongue,
        None,
        true,
    );
    let record = AtlasRecord { info, tenant: "*".into(), stored_bytes: prepared.bytes() };
    prepared.store(state, &record).await?;
    // Built in: under no tenant's quota.
    state.repo.upsert_atlas(&record, u64::MAX).await?;
    state.ready.store(true, Ordering::Relaxed);
    tracing::info!("built-in atlas demo-tongue prepared");
    Ok(())
}

//! `/v1/atlases`: an atlas is an image, an FE mesh in the image's world frame, an optional mask and
//! default parameters. `demo-tongue` is built in.

use std::path::{Path as FsPath, PathBuf};

use axum::extract::{Path, State};
use axum::http::StatusCode;
use axum::Json;
use serde::{Deserialize, Serialize};
use utoipa::ToSchema;

use super::volumes::{blocking, check_room, multipart};
use crate::io::mesh_formats::{read_mesh_bytes, write_mesh, MeshFormat, MeshFormatError, ReadOptions};
use crate::io::nifti::{read_nifti, write_volume, NiftiDtype};
use crate::mesh::Mesh;
use crate::registration::params::{Preset, RegistrationParams};
use crate::service::auth::Tenant;
use crate::service::budget::{MemoryBudget, Reservation};
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::ingest::{self, Limits};
use crate::service::openapi::{FeMaterial, PresetName};
use crate::service::store::{now_ms, rfc3339, AtlasInfo, AtlasRecord, Stored};
use crate::service::upload::{check_content_length, media_type, spool, Budget, ScratchDir};
use crate::service::AppState;
use crate::volume::Volume;

/// The `metadata` part of an atlas upload (JSON).
#[derive(Debug, Default, Deserialize, ToSchema)]
#[serde(default, deny_unknown_fields)]
pub struct AtlasMetadata {
    /// Name (default: the id).
    pub name: Option<String>,
    /// Free text.
    pub description: Option<String>,
    /// Frame of the mesh coordinates: `lps` (default) or `ras` (x and y negated on import).
    pub mesh_frame: Option<MeshFrame>,
    /// Mesh format when the `mesh` part has no file name with an extension: `vtk`, `vtu`, `msh`,
    /// `inp`, `json`.
    pub mesh_format: Option<String>,
    /// Preset for jobs that name none: `tongue` (default) or `lung`.
    #[schema(value_type = Option<PresetName>, example = "tongue")]
    pub preset: Option<Preset>,
    /// Partial parameter override for jobs that give none.
    #[schema(value_type = Option<Object>)]
    pub params: Option<serde_json::Value>,
    /// The passive tissue of the FE models of its jobs: `{c10_pa, c01_pa, c20_pa, c11_pa, c02_pa,
    /// bulk_modulus_pa, density_kg_m3}` (default: the paper's 5-parameter Mooney–Rivlin, C10 = 1037 Pa,
    /// C20 = 486 Pa, K = 2·10⁷ Pa, 1050 kg/m³).
    #[schema(value_type = Option<FeMaterial>)]
    pub fe_material: Option<crate::fe::MooneyRivlin>,
}

/// Frame of mesh coordinates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum MeshFrame {
    /// LPS mm (DICOM / ITK).
    Lps,
    /// RAS mm (NIfTI / Slicer).
    Ras,
}

/// The parts of an atlas upload.
#[derive(ToSchema, Deserialize)]
#[serde(deny_unknown_fields)]
#[allow(dead_code)]
pub struct AtlasForm {
    /// Atlas image: NIfTI, or a zip of one DICOM series.
    #[schema(value_type = String, format = Binary, content_media_type = "application/octet-stream")]
    image: Vec<u8>,
    /// Atlas FE mesh (VTK legacy, VTU, Gmsh, Abaqus, atlasmorph JSON; by the part's file name).
    #[schema(value_type = String, format = Binary, content_media_type = "application/octet-stream")]
    mesh: Vec<u8>,
    /// Optional atlas mask (NIfTI).
    #[schema(value_type = String, format = Binary, content_media_type = "application/octet-stream", required = false)]
    mask: Option<Vec<u8>>,
    /// Optional muscle file (JSON, the layout of `assets/tongue/tongue_muscles.json`: per muscle its
    /// cells and fibres through mesh nodes): element sets, and the fibres FE models activate.
    #[schema(value_type = String, format = Binary, content_media_type = "application/json", required = false)]
    muscles: Option<Vec<u8>>,
    /// Optional metadata (JSON).
    #[schema(value_type = AtlasMetadata, required = false)]
    metadata: Option<AtlasMetadata>,
}

/// Atlases visible to the tenant.
#[derive(Debug, Serialize, ToSchema)]
pub struct AtlasList {
    /// The atlases, built-in first.
    pub atlases: Vec<AtlasInfo>,
}

/// Upload an atlas.
///
/// `multipart/form-data` with parts `image`, `mesh`, optional `mask` and optional `metadata` (JSON).
#[utoipa::path(post, path = "/v1/atlases", operation_id = "upload_atlas", tag = "atlases",
    request_body(content = inline(AtlasForm), content_type = "multipart/form-data"),
    responses(
        (status = 201, description = "Stored", body = AtlasInfo),
        (status = 400, description = "Malformed request or missing part", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 413, description = "Over a size limit, or the tenant's stored bytes would pass `max_stored_bytes_per_tenant` (`storage_quota`)", body = Problem, content_type = "application/problem+json"),
        (status = 415, description = "Not multipart/form-data", body = Problem, content_type = "application/problem+json"),
        (status = 422, description = "An invalid image, mesh or parameters (`invalid_nifti`, `invalid_mesh`, `mesh_too_large`, `invalid_params`, …)", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn upload(
    State(state): State<AppState>,
    tenant: Tenant,
    request: axum::extract::Request,
) -> ApiResult<(StatusCode, Json<AtlasInfo>)> {
    let limit = state.config.max_body_bytes;
    check_content_length(request.headers(), limit)?;
    let mt = media_type(request.headers());
    if mt != "multipart/form-data" {
        return Err(ApiError::UnsupportedMediaType { got: mt, expected: "multipart/form-data" });
    }
    check_room(&state, &tenant).await?;
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let mut mp = multipart(request).await?;
    let mut budget = Budget { limit, used: 0 };
    let (mut image, mut mesh, mut mask, mut meta) = (None, None, None, AtlasMetadata::default());
    let mut muscles = None;
    let mut mesh_name = String::new();
    while let Some(field) = mp.next_field().await.map_err(super::volumes::multipart_error(limit))? {
        let name = field.name().unwrap_or("").to_string();
        let path = scratch.0.join(format!("part-{name}"));
        match name.as_str() {
            "image" | "mask" | "mesh" | "muscles" | "metadata" => {}
            other => {
                return Err(ApiError::InvalidRequest(format!(
                    "unexpected part '{other}': an atlas has parts image, mesh, mask, muscles, metadata"
                )))
            }
        }
        if name == "mesh" {
            mesh_name = field.file_name().unwrap_or("").to_string();
        }
        let sp = spool(field, &path, &mut budget).await?;
        match name.as_str() {
            "image" => image = Some(sp.path),
            "mask" => mask = Some(sp.path),
            "mesh" => mesh = Some(sp.path),
            "muscles" => muscles = Some(sp.path),
            _ => {
                let text = tokio::fs::read(&sp.path).await.map_err(|e| ApiError::Internal(e.to_string()))?;
                // `null` (the schema's "no metadata") keeps the defaults.
                let given: Option<AtlasMetadata> = serde_json::from_slice(&text)
                    .map_err(|e| ApiError::InvalidRequest(format!("metadata part: {e}")))?;
                meta = given.unwrap_or_default();
            }
        }
    }
    let image = image.ok_or_else(|| ApiError::InvalidRequest("the 'image' part is missing".into()))?;
    let mesh = mesh.ok_or_else(|| ApiError::InvalidRequest("the 'mesh' part is missing".into()))?;
    let preset = meta.preset.unwrap_or(Preset::Tongue);
    if let Some(p) = &meta.params {
        let resolved = crate::registration::params::apply_override(&RegistrationParams::preset(preset), p)
            .map_err(ApiError::InvalidParams)?;
        resolved.validate().map_err(ApiError::InvalidParams)?;
    }
    if let Some(m) = &meta.fe_material {
        m.validate().map_err(|e| ApiError::InvalidParams(format!("metadata.fe_material: {e}")))?;
    }
    let format = mesh_format(&mesh_name, meta.mesh_format.as_deref())?;
    let limits = state.limits();
    let (max_elements, max_nodes) = (state.config.max_mesh_elements, state.config.max_mesh_nodes);
    let frame = meta.mesh_frame.unwrap_or(MeshFrame::Lps);
    let dir = scratch.0.clone();
    let memory = state.ingest_budget.clone();
    let prepared = blocking(move || {
        let (image, _image_memory) = load_image(&image, &dir, "image", &limits, &memory)?;
        let mask = mask.map(|m| load_image(&m, &dir, "mask", &limits, &memory)).transpose()?;
        let (mask, _mask_memory) = mask.map_or((None, None), |(m, r)| (Some(m), Some(r)));
        // The file's bytes, the parsed mesh and its arrays: reserve 4 × the file.
        let mesh_len = std::fs::metadata(&mesh).map(|m| m.len()).unwrap_or(0);
        let _mesh_memory = memory.reserve_blocking(mesh_len.saturating_mul(4))?;
        let bytes = std::fs::read(&mesh).map_err(|e| ApiError::Internal(e.to_string()))?;
        // The readers refuse a declared count over the limits before allocating for it.
        let opts = ReadOptions {
            max_nodes: usize::try_from(max_nodes).unwrap_or(usize::MAX),
            max_cells: usize::try_from(max_elements).unwrap_or(usize::MAX),
            ..ReadOptions::default()
        };
        let mut mesh = read_mesh_bytes(&bytes, format, &opts).map_err(|e| match e {
            MeshFormatError::TooLarge { what, count, limit, .. } => ApiError::MeshTooLarge {
                what: if what == "nodes" { "nodes" } else { "elements" },
                count,
                limit,
            },
            other => ApiError::InvalidMesh(other.to_string()),
        })?;
        check_mesh(&mesh, max_elements, max_nodes)?;
        if frame == MeshFrame::Ras {
            mesh.ras_to_lps();
        }
        let muscles =
            muscles.map(|p| std::fs::read(p).map_err(|e| ApiError::Internal(e.to_string()))).transpose()?;
        Prepared::write(&dir, image, mask, mesh, muscles.as_deref())
    })
    .await?;
    let id = format!("atl_{}", uuid::Uuid::new_v4().simple());
    let mut info = prepared.info(
        &id,
        meta.name.unwrap_or_else(|| id.clone()),
        meta.description.unwrap_or_default(),
        preset,
        meta.params,
        false,
    );
    info.fe_material = meta.fe_material;
    let record = AtlasRecord { info, tenant: tenant.0.clone(), stored_bytes: prepared.bytes() };
    prepared.store(&state, &record).await?;
    let quota = state.config.max_stored_bytes_per_tenant;
    if let Stored::OverQuota { used } = state.repo.upsert_atlas(&record, quota).await? {
        state.blobs.delete_prefix(&record.prefix()).await?;
        return Err(ApiError::StorageQuota { used, need: record.stored_bytes, limit: quota });
    }
    Ok((StatusCode::CREATED, Json(record.info)))
}

fn mesh_format(file_name: &str, given: Option<&str>) -> ApiResult<MeshFormat> {
    let name = match given {
        Some(ext) => format!("mesh.{ext}"),
        None if !file_name.is_empty() => file_name.to_string(),
        None => {
            return Err(ApiError::InvalidRequest(
                "the mesh part has no file name: give one (e.g. tongue.vtk) or metadata.mesh_format".into(),
            ))
        }
    };
    match MeshFormat::from_path(FsPath::new(&name)) {
        Ok(MeshFormat::Ansys) => {
            Err(ApiError::InvalidMesh("ANSYS meshes are two files; convert to .vtk or .msh first".into()))
        }
        Ok(f) => Ok(f),
        Err(e) => Err(ApiError::InvalidMesh(e.to_string())),
    }
}

fn check_mesh(mesh: &Mesh, max_elements: u64, max_nodes: u64) -> ApiResult<()> {
    if mesh.cells.len() as u64 > max_elements {
        return Err(ApiError::MeshTooLarge {
            what: "elements",
            count: mesh.cells.len() as u64,
            limit: max_elements,
        });
    }
    if mesh.points.len() as u64 > max_nodes {
        return Err(ApiError::MeshTooLarge {
            what: "nodes",
            count: mesh.points.len() as u64,
            limit: max_nodes,
        });
    }
    if mesh.cells.is_empty() {
        return Err(ApiError::InvalidMesh("the mesh has no volume elements".into()));
    }
    Ok(())
}

/// An uploaded image part decoded into a volume (NIfTI, or a zip of one DICOM series).
/// Read an atlas image part (NIfTI, or a zip of one DICOM series) into a volume, with the memory it
/// holds reserved from the ingest budget until the reservation is dropped.
fn load_image(
    path: &FsPath,
    dir: &FsPath,
    what: &str,
    limits: &Limits,
    budget: &MemoryBudget,
) -> ApiResult<(Volume, Reservation)> {
    let nifti = if ingest::sniff_nifti(path) {
        path.to_path_buf()
    } else if ingest::sniff_zip(path) {
        ingest::check_zip(path, limits)?;
        let out = dir.join(format!("{what}-dicom"));
        std::fs::create_dir_all(&out).map_err(|e| ApiError::Internal(e.to_string()))?;
        let mut series = ingest::dicom(path, &out, limits, budget)?;
        if series.len() != 1 {
            return Err(ApiError::InvalidDicom(format!(
                "the {what} zip holds {} series; send exactly one",
                series.len()
            )));
        }
        series.remove(0).file
    } else {
        return Err(ApiError::InvalidRequest(format!(
            "the '{what}' part is neither NIfTI nor a zip of DICOM files"
        )));
    };
    let checked = ingest::nifti(&nifti, limits)?;
    // read_nifti holds the stored samples and the f32 volume (at most 8 + 4 bytes a voxel).
    let voxels: u64 = checked.shape.iter().map(|&d| d as u64).product();
    let reserved = budget.reserve_blocking(voxels.saturating_mul(12))?;
    let img = read_nifti(&nifti).map_err(ApiError::nifti)?;
    Ok((img.into_volume(), reserved))
}

/// An atlas written to local files, ready to store.
pub struct Prepared {
    image: PathBuf,
    mesh: PathBuf,
    mask: Option<PathBuf>,
    muscles: Option<PathBuf>,
    shape: [usize; 3],
    spacing: [f64; 3],
    nodes: usize,
    elements: usize,
    kinds: std::collections::BTreeMap<String, usize>,
    sets: Vec<String>,
}

impl Prepared {
    /// Write the atlas parts (image and mask as NIfTI float32 / uint8, mesh as JSON, the muscle
    /// file as given) into `dir`. The muscle file's element sets are added to the mesh (through its
    /// `parent_hex` cell array when it has one, as for the mixed-element atlas), which checks its
    /// cell indices; its fibres are used by the FE models.
    pub fn write(
        dir: &FsPath,
        image: Volume,
        mask: Option<Volume>,
        mut mesh: Mesh,
        muscles: Option<&[u8]>,
    ) -> ApiResult<Self> {
        let internal = |e: &dyn std::fmt::Display| ApiError::Internal(e.to_string());
        let muscles_path = match muscles {
            Some(bytes) => {
                let via = mesh.cell_data.iter().any(|a| a.name == "parent_hex").then_some("parent_hex");
                let invalid = |e: MeshFormatError| ApiError::InvalidMesh(format!("muscles part: {e}"));
                crate::io::mesh_formats::muscles::parse_muscle_file(bytes, "muscles").map_err(invalid)?;
                crate::io::mesh_formats::muscles::attach_muscles_bytes(&mut mesh, bytes, "muscles", via)
                    .map_err(invalid)?;
                let p = dir.join("atlas-muscles.json");
                std::fs::write(&p, bytes).map_err(|e| internal(&e))?;
                Some(p)
            }
            None => None,
        };
        let image_path = dir.join("atlas-image.nii");
        write_volume(&image_path, &image, NiftiDtype::Float32).map_err(|e| internal(&e))?;
        let mask_path = match &mask {
            Some(m) => {
                let p = dir.join("atlas-mask.nii");
                write_volume(&p, m, NiftiDtype::UInt8).map_err(|e| internal(&e))?;
                Some(p)
            }
            None => None,
        };
        let mesh_path = dir.join("atlas-mesh.json");
        write_mesh(&mesh_path, &mesh).map_err(|e| internal(&e))?;
        let kinds = mesh
            .count_by_kind()
            .into_iter()
            .map(|(k, n)| {
                (
                    serde_json::to_value(k)
                        .ok()
                        .and_then(|v| v.as_str().map(String::from))
                        .unwrap_or_default(),
                    n,
                )
            })
            .collect();
        Ok(Self {
            image: image_path,
            mesh: mesh_path,
            mask: mask_path,
            muscles: muscles_path,
            shape: image.geometry.shape,
            spacing: image.geometry.spacing,
            nodes: mesh.points.len(),
            elements: mesh.cells.len(),
            kinds,
            sets: mesh.element_sets.keys().cloned().collect(),
        })
    }

    /// The API view of the atlas.
    pub fn info(
        &self,
        id: &str,
        name: String,
        description: String,
        preset: Preset,
        params: Option<serde_json::Value>,
        builtin: bool,
    ) -> AtlasInfo {
        AtlasInfo {
            id: id.to_string(),
            name,
            description,
            nodes: self.nodes,
            elements: self.elements,
            element_kinds: self.kinds.clone(),
            element_sets: self.sets.clone(),
            has_mask: self.mask.is_some(),
            image_shape: self.shape,
            image_spacing: self.spacing,
            default_preset: preset,
            default_params: params,
            builtin,
            created_at: rfc3339(now_ms()),
            has_fibres: self.muscles.is_some(),
            fe_material: None,
        }
    }

    /// Bytes of the files [`Prepared::store`] puts.
    pub fn bytes(&self) -> u64 {
        [Some(&self.image), Some(&self.mesh), self.mask.as_ref(), self.muscles.as_ref()]
            .into_iter()
            .flatten()
            .map(|p| std::fs::metadata(p).map(|m| m.len()).unwrap_or(0))
            .sum()
    }

    /// Put the files into the blob store under the record's keys.
    pub async fn store(&self, state: &AppState, record: &AtlasRecord) -> ApiResult<()> {
        state.blobs.put_file(&record.image_key(), &self.image).await?;
        state.blobs.put_file(&record.mesh_key(), &self.mesh).await?;
        if let Some(m) = &self.mask {
            state.blobs.put_file(&record.mask_key(), m).await?;
        }
        if let Some(m) = &self.muscles {
            state.blobs.put_file(&record.muscles_key(), m).await?;
        }
        Ok(())
    }
}

/// List atlases.
#[utoipa::path(get, path = "/v1/atlases", operation_id = "list_atlases", tag = "atlases",
    responses(
        (status = 200, description = "The tenant's atlases and the built-in ones", body = AtlasList),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn list(State(state): State<AppState>, tenant: Tenant) -> ApiResult<Json<AtlasList>> {
    let mut atlases: Vec<AtlasInfo> =
        state.repo.atlases(&tenant.0).await?.into_iter().map(|a| a.info).collect();
    atlases.sort_by_key(|a| !a.builtin);
    Ok(Json(AtlasList { atlases }))
}

/// Describe an atlas.
#[utoipa::path(get, path = "/v1/atlases/{id}", operation_id = "get_atlas", tag = "atlases",
    params(("id" = String, Path, description = "Atlas id (`demo-tongue` is built in)")),
    responses(
        (status = 200, description = "The atlas", body = AtlasInfo),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such atlas for this tenant", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn get(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
) -> ApiResult<Json<AtlasInfo>> {
    let a = state.repo.atlas(&tenant.0, &id).await?.ok_or(ApiError::NotFound { what: "atlas", id })?;
    Ok(Json(a.info))
}

//! A succeeded job's results, streamed from the blob store (409 while the job has not succeeded).

use axum::body::Body;
use axum::extract::{Path, Query, State};
use axum::http::{header, HeaderValue};
use axum::response::{IntoResponse, Response};
use serde::Deserialize;
use utoipa::IntoParams;

use super::volumes::blocking;
use crate::fe::folder::Solver;
use crate::fe::package::{model_zip_name, write_model_zip, FeModelJob};
use crate::io::mesh_formats::muscles::read_muscle_file;
use crate::io::mesh_formats::{read_mesh, write_mesh, ReadOptions};
use crate::mesh::Mesh;
use crate::preview::Plane;
use crate::service::auth::Tenant;
use crate::service::error::{ApiError, ApiResult, Problem};
use crate::service::jobs::result_prefix;
use crate::service::openapi::Binary;
use crate::service::store::{JobRecord, JobState};
use crate::service::upload::ScratchDir;
use crate::service::AppState;

/// The key of a succeeded job's result file: under the attempt that succeeded, or where jobs
/// stored before attempt-scoped results kept it (`results/{id}/{file}`).
async fn result_key(state: &AppState, j: &JobRecord, file: &str) -> ApiResult<String> {
    let key = format!("{}/{file}", result_prefix(&j.id, j.attempts));
    let legacy = format!("results/{}/{file}", j.id);
    if state.blobs.local_path(&key).await?.is_none() && state.blobs.local_path(&legacy).await?.is_some() {
        return Ok(legacy);
    }
    Ok(key)
}

async fn succeeded(state: &AppState, tenant: &Tenant, id: &str) -> ApiResult<JobRecord> {
    let j = state
        .repo
        .job(&tenant.0, id)
        .await?
        .ok_or_else(|| ApiError::NotFound { what: "job", id: id.to_string() })?;
    if j.state != JobState::Succeeded {
        return Err(ApiError::NotFinished { state: j.state.as_str().into() });
    }
    Ok(j)
}

fn internal(e: &dyn std::fmt::Display) -> ApiError {
    ApiError::Internal(e.to_string())
}

/// A result made from the job's stored mesh the first time it is asked for, then kept under `key`:
/// `make(mesh, scratch, out)` writes `out` (named `file`, in the scratch folder) off the runtime.
async fn made_once<F>(state: &AppState, j: &JobRecord, key: &str, file: &str, make: F) -> ApiResult<()>
where
    F: FnOnce(Mesh, &std::path::Path, &std::path::Path) -> ApiResult<()> + Send + 'static,
{
    if state.blobs.local_path(key).await?.is_some() {
        return Ok(());
    }
    let src = state
        .blobs
        .local_path(&result_key(state, j, "mesh.vtk").await?)
        .await?
        .ok_or_else(|| ApiError::NoSuchResult("this job has no mesh".into()))?;
    let scratch = ScratchDir::new(&state.blobs.scratch())?;
    let (dir, out) = (scratch.0.clone(), scratch.0.join(file));
    let out2 = out.clone();
    blocking(move || {
        let m = read_mesh(&src, &ReadOptions::default()).map_err(|e| internal(&e))?;
        make(m, &dir, &out2)
    })
    .await?;
    state.blobs.put_file(key, &out).await?;
    Ok(())
}

async fn send(
    state: &AppState,
    key: &str,
    content_type: &'static str,
    filename: Option<&str>,
) -> ApiResult<Response> {
    let Some((len, reader)) = state.blobs.open(key).await? else {
        return Err(ApiError::NoSuchResult(format!(
            "this job has no {}",
            key.rsplit('/').next().unwrap_or(key)
        )));
    };
    let body = Body::from_stream(tokio_util::io::ReaderStream::with_capacity(reader, 256 * 1024));
    let mut resp = body.into_response();
    let h = resp.headers_mut();
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(header::CONTENT_LENGTH, HeaderValue::from(len));
    if let Some(name) = filename {
        if let Ok(v) = HeaderValue::from_str(&format!("attachment; filename=\"{name}\"")) {
            h.insert(header::CONTENT_DISPOSITION, v);
        }
    }
    Ok(resp)
}

/// Mesh format of a download.
#[derive(Debug, Clone, Copy, Deserialize, utoipa::ToSchema, Default, PartialEq, Eq)]
#[serde(rename_all = "snake_case")]
pub enum MeshDownload {
    /// VTK legacy.
    #[default]
    Vtk,
    /// VTK XML unstructured grid.
    Vtu,
    /// Gmsh 4.1.
    Msh,
    /// Abaqus.
    Inp,
    /// FEBio 4.
    Feb,
    /// atlasmorph JSON.
    Json,
}

impl MeshDownload {
    fn ext(self) -> &'static str {
        match self {
            MeshDownload::Vtk => "vtk",
            MeshDownload::Vtu => "vtu",
            MeshDownload::Msh => "msh",
            MeshDownload::Inp => "inp",
            MeshDownload::Feb => "feb",
            MeshDownload::Json => "json",
        }
    }
}

/// `?format=` of the mesh download.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct MeshQuery {
    /// `vtk` (default), `vtu`, `msh`, `inp`, `feb` or `json`.
    pub format: Option<MeshDownload>,
}

/// `?plane=` of the preview.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct PreviewQuery {
    /// `sagittal` (default), `coronal` or `axial`.
    #[param(value_type = Option<String>, pattern = "^(sagittal|coronal|axial)$")]
    pub plane: Option<Plane>,
}

/// The morphed FE mesh.
///
/// In the subject's LPS frame (mm), with the atlas' element sets, fibres, cell data and per-element
/// quality arrays.
#[utoipa::path(get, path = "/v1/jobs/{id}/mesh", operation_id = "get_mesh", tag = "results",
    params(("id" = String, Path, description = "Job id"), MeshQuery),
    responses(
        (status = 200, description = "The mesh file (named `{id}.{format}` in `Content-Disposition`)", content_type = "application/octet-stream", body = inline(Binary)),
        (status = 400, description = "Unknown format", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn mesh(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    query: Result<Query<MeshQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = query.map_err(|_| {
        ApiError::InvalidRequest("format must be one of vtk, vtu, msh, inp, feb, json".into())
    })?;
    let j = succeeded(&state, &tenant, &id).await?;
    let format = q.format.unwrap_or_default();
    let key = result_key(&state, &j, &format!("mesh.{}", format.ext())).await?;
    if format != MeshDownload::Vtk {
        let file = format!("mesh.{}", format.ext());
        made_once(&state, &j, &key, &file, |m, _, out| write_mesh(out, &m).map_err(|e| internal(&e))).await?;
    }
    let name = format!("{id}.{}", format.ext());
    // An attachment in any format: one documented media type, the file name tells the format.
    send(&state, &key, "application/octet-stream", Some(&name)).await
}

/// `?solver=` of the FE model download.
#[derive(Debug, Deserialize, IntoParams)]
#[into_params(parameter_in = Query)]
pub struct FeModelQuery {
    /// `calculix` or `febio` (default: the job's `fe_model.solver`, else `calculix`).
    #[param(value_type = Option<String>, pattern = "^(calculix|febio)$")]
    pub solver: Option<Solver>,
}

/// The FE model of the morphed mesh, as a zip of the folder `atlasmorph fe-model` writes.
///
/// `model.inp` (CalculiX) or `model.feb` (FEBio 4), `mesh.vtu`, `fe_model.json`; with the job's
/// `fe_model` option its activations, passive regions and gravity (else a passive model with the
/// mandible and base fixed), and, when the job simulated it, CalculiX's results (`result.vtu`,
/// `summary.json`, `displacement.png`). Made once per solver, then kept.
#[utoipa::path(get, path = "/v1/jobs/{id}/fe-model", operation_id = "get_fe_model", tag = "results",
    params(("id" = String, Path, description = "Job id"), FeModelQuery),
    responses(
        (status = 200, description = "The model folder as a zip (named `{id}_fe_model_{solver}.zip`)", content_type = "application/zip", body = inline(Binary)),
        (status = 400, description = "Unknown solver", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn fe_model(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    query: Result<Query<FeModelQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) = query.map_err(|_| ApiError::InvalidRequest("solver must be calculix or febio".into()))?;
    let j = succeeded(&state, &tenant, &id).await?;
    let model = match (j.spec.fe_model.clone(), q.solver) {
        (Some(m), None) => m,
        (Some(m), Some(s)) if s == m.solver => m,
        // Another solver than the job's: the same model, not solved.
        (Some(m), Some(solver)) => FeModelJob { solver, simulate: false, ..m },
        (None, s) => FeModelJob {
            solver: s.unwrap_or(Solver::Calculix),
            spec: crate::fe::FeSpec::default(),
            simulate: false,
        },
    };
    let file = model_zip_name(model.solver);
    let key = result_key(&state, &j, file).await?;
    // The atlas' muscle file gives the fibres (jobs activate muscles only of atlases that have one).
    let atlas = state.repo.atlas(&tenant.0, &j.spec.atlas_id).await?;
    let muscles = match atlas.filter(|a| a.info.has_fibres) {
        Some(a) => state.blobs.local_path(&a.muscles_key()).await?,
        None => None,
    };
    made_once(&state, &j, &key, file, move |m, scratch, out| {
        let muscles = muscles.map(|p| read_muscle_file(&p).map_err(|e| internal(&e))).transpose()?;
        write_model_zip(&scratch.join("fe_model"), &m, &model, muscles.as_ref(), None, out)
            .map(drop)
            .map_err(|e| internal(&e))
    })
    .await?;
    let solver = file.trim_start_matches("fe_model_").trim_end_matches(".zip");
    send(&state, &key, "application/zip", Some(&format!("{id}_fe_model_{solver}.zip"))).await
}

/// A stored result as a route; `$ok` is its documented 200 response (a JSON object or
/// [`Binary`] bytes of the route's content type).
macro_rules! result_route {
    ($fn:ident, $opid:literal, $path:literal, $file:literal, $ct:literal, $doc:literal, $ok:tt) => {
        #[doc = $doc]
        #[utoipa::path(get, path = $path, operation_id = $opid, tag = "results",
            params(("id" = String, Path, description = "Job id")),
            responses(
                $ok,
                (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
                (status = 404, description = "No such job, or the job has no such result", body = Problem, content_type = "application/problem+json"),
                (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
            ))]
        pub async fn $fn(State(state): State<AppState>, tenant: Tenant, Path(id): Path<String>) -> ApiResult<Response> {
            let j = succeeded(&state, &tenant, &id).await?;
            send(&state, &result_key(&state, &j, $file).await?, $ct, None).await
        }
    };
}

result_route!(
    quality,
    "get_quality",
    "/v1/jobs/{id}/quality",
    "quality.json",
    "application/json",
    "Quality of the morphed mesh next to its atlas' (paper Tables 1–2, JR/Q distributions; the JSON of `atlasmorph quality MESH --atlas ATLAS --json`).",
    (status = 200, description = "Quality summary", content_type = "application/json", body = Object)
);
result_route!(
    registration,
    "get_registration",
    "/v1/jobs/{id}/registration",
    "registration.json",
    "application/json",
    "The registration report: parameters, per-cycle MRF energies and bounds, Jacobian, timings.",
    (status = 200, description = "Registration report", content_type = "application/json", body = Object)
);
result_route!(
    overlap,
    "get_overlap",
    "/v1/jobs/{id}/overlap",
    "overlap.json",
    "application/json",
    "Overlap of the warped atlas mask with the subject mask (Dice, Jaccard, Hausdorff, mean surface distance, mm).",
    (status = 200, description = "Overlap figures (only when both masks were given)", content_type = "application/json", body = Object)
);
result_route!(
    simulation,
    "get_simulation",
    "/v1/jobs/{id}/simulation",
    "simulation.json",
    "application/json",
    "The CalculiX solve of the job's FE model (`fe_model.simulate`): converged, increments, solve seconds, maximum displacement and where, front and side displacements.",
    (status = 200, description = "Solve summary (only when the job simulated its model)", content_type = "application/json", body = Object)
);
result_route!(
    displacement,
    "get_displacement",
    "/v1/jobs/{id}/displacement",
    "displacement.nii.gz",
    "application/gzip",
    "The dense displacement T(x) − x on the subject grid (NIfTI, intent 1007 vector, LPS mm).",
    (
        status = 200,
        description = "NIfTI displacement field",
        content_type = "application/gzip",
        body = inline(Binary)
    )
);
result_route!(
    warped_atlas,
    "get_warped_atlas",
    "/v1/jobs/{id}/warped-atlas",
    "warped_atlas.nii.gz",
    "application/gzip",
    "The atlas image warped onto the subject grid (NIfTI float32).",
    (status = 200, description = "NIfTI image", content_type = "application/gzip", body = inline(Binary))
);

/// A preview PNG: a subject slice with the morphed mesh's outline (like the paper's Fig. 7).
#[utoipa::path(get, path = "/v1/jobs/{id}/preview.png", operation_id = "get_preview", tag = "results",
    params(("id" = String, Path, description = "Job id"), PreviewQuery),
    responses(
        (status = 200, description = "PNG image", content_type = "image/png", body = inline(Binary)),
        (status = 400, description = "Unknown plane", body = Problem, content_type = "application/problem+json"),
        (status = 401, description = "Missing or unknown token", body = Problem, content_type = "application/problem+json"),
        (status = 404, description = "No such job", body = Problem, content_type = "application/problem+json"),
        (status = 409, description = "The job has not succeeded", body = Problem, content_type = "application/problem+json"),
    ))]
pub async fn preview(
    State(state): State<AppState>,
    tenant: Tenant,
    Path(id): Path<String>,
    query: Result<Query<PreviewQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let Query(q) =
        query.map_err(|_| ApiError::InvalidRequest("plane must be sagittal, coronal or axial".into()))?;
    let j = succeeded(&state, &tenant, &id).await?;
    let plane = match q.plane.unwrap_or(Plane::Sagittal) {
        Plane::Sagittal => "sagittal",
        Plane::Coronal => "coronal",
        Plane::Axial => "axial",
    };
    send(&state, &result_key(&state, &j, &format!("preview_{plane}.png")).await?, "image/png", None).await
}

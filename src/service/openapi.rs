//! The OpenAPI document, generated from the handlers' annotations (committed as
//! `openapi/openapi.json`; `tests/openapi.rs` fails when that file is stale or incomplete).

use utoipa::OpenApi;

use super::error::Problem;
use super::job_limits::JobCost;
use super::routes::{
    atlases, batch_report, batches, dicomweb, jobs, ops, results, retrieve, series, volumes,
};
use super::store::{
    AtlasInfo, ExportState, JobFailure, JobSource, JobState, Priority, Progress, SeriesState, Via, VolumeInfo,
};

// A file's raw bytes as a request or response body: `{"type": "string", "format": "binary"}`, which
// client generators map to a file or bytes type. Documentation only; handlers stream the bytes.
/// The file's bytes.
#[derive(utoipa::ToSchema)]
#[schema(value_type = String, format = Binary)]
#[allow(dead_code)]
pub struct Binary(Vec<u8>);

/// A parameter preset (the documented form of `registration::params::Preset`).
#[derive(utoipa::ToSchema)]
#[schema(rename_all = "snake_case")]
#[allow(dead_code)]
pub enum PresetName {
    /// Head and neck MR (tongue atlas).
    Tongue,
    /// Thorax CT (lung atlas).
    Lung,
}

/// The passive tissue of an atlas' FE models (the documented form of `fe::MooneyRivlin`): any of the
/// fields; those left out take the paper's values.
#[derive(utoipa::ToSchema, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
#[allow(dead_code)]
pub struct FeMaterial {
    /// C10 (Pa); the paper's 1037.
    c10_pa: f64,
    /// C01 (Pa); 0.
    c01_pa: f64,
    /// C20 (Pa); 486.
    c20_pa: f64,
    /// C11 (Pa); 0.
    c11_pa: f64,
    /// C02 (Pa); 0.
    c02_pa: f64,
    /// Bulk modulus K (Pa), at least the shear modulus 2 (C10 + C01); 2·10⁷.
    bulk_modulus_pa: f64,
    /// Density (kg/m³), positive; 1050.
    density_kg_m3: f64,
}

impl Default for FeMaterial {
    fn default() -> Self {
        let m = crate::fe::MooneyRivlin::default();
        Self {
            c10_pa: m.c10_pa,
            c01_pa: m.c01_pa,
            c20_pa: m.c20_pa,
            c11_pa: m.c11_pa,
            c02_pa: m.c02_pa,
            bulk_modulus_pa: m.bulk_modulus_pa,
            density_kg_m3: m.density_kg_m3,
        }
    }
}

/// The API.
#[derive(OpenApi)]
#[openapi(
    info(
        title = "atlasmorph",
        description = "Patient-specific finite-element meshes from an MRI or CT, with no segmentation: an atlas \
            image is registered onto the subject's image (affine, then multi-level MRF B-spline FFD) and the \
            atlas FE mesh is moved through the inverse transform. Units: mm, LPS world frame. Errors are \
            `application/problem+json` with a stable `code`.",
        license(name = "MIT OR Apache-2.0")
    ),
    paths(
        volumes::upload, volumes::get, volumes::delete,
        atlases::upload, atlases::list, atlases::get,
        jobs::create, jobs::list, jobs::get, jobs::cancel, jobs::retry, jobs::events,
        batches::create, batches::list, batches::get, batches::cancel, batches::report,
        results::mesh, results::quality, results::registration, results::overlap,
        results::displacement, results::warped_atlas, results::preview, results::fe_model,
        results::simulation,
        dicomweb::store, dicomweb::store_study, series::list, retrieve::retrieve,
        ops::healthz, ops::readyz, ops::metrics, ops::openapi,
    ),
    components(schemas(
        Problem, VolumeInfo, volumes::VolumeList, AtlasInfo, atlases::AtlasList, atlases::AtlasMetadata,
        atlases::MeshFrame, jobs::CreateJob, PresetName, jobs::JobView, jobs::JobList, jobs::JobTimings, jobs::JobLinks,
        JobState, Priority, Progress, JobFailure, JobCost, results::MeshDownload, ops::Health, jobs::FeModelOption,
        FeMaterial, batches::CreateBatch, batches::BatchItem, batches::BatchView, batches::BatchList,
        batches::BatchCounts, batches::BatchLinks, batch_report::BatchReport, batch_report::ReportRow,
        batch_report::ReportSummary, batch_report::FigureSummary,
        series::SeriesView, series::SeriesList, retrieve::RetrieveRequest, SeriesState, Via, JobSource, jobs::ExportView, ExportState,
    )),
    modifiers(&BearerAuth, &RateLimited),
    security(("bearer" = [])),
    tags(
        (name = "volumes", description = "Subject images and masks (NIfTI, DICOM)"),
        (name = "atlases", description = "Atlas image + FE mesh pairs"),
        (name = "jobs", description = "Registration and morphing jobs"),
        (name = "batches", description = "Many subjects against one atlas: one job per item, followed and reported as one"),
        (name = "results", description = "Results of a succeeded job"),
        (name = "dicomweb", description = "DICOM in: STOW-RS, and the series received by it and by C-STORE"),
        (name = "operations", description = "Health, metrics, this document"),
    )
)]
pub struct ApiDoc;

struct BearerAuth;

impl utoipa::Modify for BearerAuth {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::security::{HttpAuthScheme, HttpBuilder, SecurityScheme};
        let components = openapi.components.get_or_insert_with(Default::default);
        components.add_security_scheme(
            "bearer",
            SecurityScheme::Http(
                HttpBuilder::new()
                    .scheme(HttpAuthScheme::Bearer)
                    .description(Some(
                        "API token (`atlasmorph token create`). Required on non-loopback addresses; \
                         optional on loopback, where requests without one act as the tenant `local`.",
                    ))
                    .build(),
            ),
        );
    }
}

/// Every operation that takes a token counts against the tenant's request rate: a 429
/// `rate_limited` response on each, added here rather than in every handler's annotation.
struct RateLimited;

/// What a 429 of the rate limit says.
const RATE_LIMITED: &str = "Over the tenant's request rate (`rate_limited`, `tenant_requests_per_second`, \
    `tenant_request_burst`); see Retry-After";

impl utoipa::Modify for RateLimited {
    fn modify(&self, openapi: &mut utoipa::openapi::OpenApi) {
        use utoipa::openapi::{RefOr, Response};
        let problem = || {
            utoipa::openapi::ContentBuilder::new()
                .schema(Some(utoipa::openapi::Ref::from_schema_name("Problem")))
                .build()
        };
        for item in openapi.paths.paths.values_mut() {
            for op in [&mut item.get, &mut item.post, &mut item.put, &mut item.delete, &mut item.patch]
                .into_iter()
                .flatten()
            {
                let responses = &mut op.responses.responses;
                if !responses.contains_key("401") {
                    continue;
                }
                match responses.get_mut("429") {
                    Some(RefOr::T(r)) => r.description = format!("{}; or {}", r.description, RATE_LIMITED),
                    Some(RefOr::Ref(_)) => {}
                    None => {
                        let r = utoipa::openapi::ResponseBuilder::new()
                            .description(RATE_LIMITED)
                            .content("application/problem+json", problem())
                            .build();
                        responses.insert("429".to_string(), RefOr::T::<Response>(r));
                    }
                }
            }
        }
    }
}

/// The document.
pub fn document() -> utoipa::openapi::OpenApi {
    ApiDoc::openapi()
}

/// The document as pretty JSON with a final newline (the committed form).
pub fn document_json() -> String {
    let mut s = document().to_pretty_json().unwrap_or_else(|_| "{}".into());
    s.push('\n');
    s
}

"""The whole job flow through a client generated from openapi/openapi.json by openapi-python-client.

    python client_flow.py BASE_URL TOKEN DEMO_INPUTS_DIR

BASE_URL is a running `atlasmorph serve` with at least one worker; TOKEN an API token of it;
DEMO_INPUTS_DIR holds `atlasmorph demo --inputs-only` output. The generated package
`atlasmorph_client` must be importable (`.ci/contract` generates it and sets PYTHONPATH).

Every request goes through the generated client, typed where the document allows: list atlases
(the built-in one has `default_params: null`), upload an atlas (multipart) and a subject volume
(raw NIfTI body), create a job without `params` (the atlas's defaults apply), wait for it, download
the mesh, quality and preview, and read problem+json errors.
"""

import sys
import time
from io import BytesIO
from pathlib import Path

from atlasmorph_client import AuthenticatedClient
from atlasmorph_client.api.atlases import list_atlases, upload_atlas
from atlasmorph_client.api.jobs import create_job, get_job
from atlasmorph_client.api.results import get_displacement, get_mesh, get_preview, get_quality
from atlasmorph_client.api.volumes import get_volume, upload_volume
from atlasmorph_client.models import (
    AtlasInfo,
    AtlasList,
    AtlasMetadata,
    AtlasMetadataParamsType0,
    CreateJob,
    JobState,
    JobView,
    Problem,
    UploadAtlasBody,
    VolumeList,
)
from atlasmorph_client.types import File

# One FFD level of few cycles keeps the job short (the Rust tests' `quick_params`).
QUICK_PARAMS = {"stages": [{"levels": 2, "cycles": 2}]}
JOB_TIMEOUT_S = 300


def check(cond, what):
    if not cond:
        raise AssertionError(what)


def main(base, token, inputs):
    inputs = Path(inputs)
    client = AuthenticatedClient(base_url=base, token=token, timeout=120.0, raise_on_unexpected_status=True)
    with client as c:
        atlases = list_atlases.sync(client=c)
        check(isinstance(atlases, AtlasList), f"list_atlases: {atlases!r}")
        builtin = next(a for a in atlases.atlases if a.id == "demo-tongue")
        check(builtin.default_params is None, f"built-in default_params: {builtin.default_params!r}")

        # An atlas whose default parameters are quick, so that the job below needs none.
        params = AtlasMetadataParamsType0.from_dict(QUICK_PARAMS)
        form = UploadAtlasBody(
            image=File(payload=BytesIO((inputs / "atlas_image.nii.gz").read_bytes()), file_name="atlas.nii.gz"),
            mesh=File(payload=BytesIO((inputs / "atlas_mesh.vtk").read_bytes()), file_name="atlas_mesh.vtk"),
            metadata=AtlasMetadata(name="contract quick tongue", params=params),
        )
        atlas = upload_atlas.sync(client=c, body=form)
        check(isinstance(atlas, AtlasInfo), f"upload_atlas: {atlas!r}")
        check(atlas.default_params is not None, f"uploaded atlas default_params: {atlas.default_params!r}")

        # The subject as a raw NIfTI body (application/octet-stream), not multipart.
        raw = File(payload=BytesIO((inputs / "subject.nii.gz").read_bytes()), file_name="subject.nii.gz")
        volumes = upload_volume.sync(client=c, body=raw)
        check(isinstance(volumes, VolumeList) and len(volumes.volumes) == 1, f"upload_volume: {volumes!r}")
        subject = volumes.volumes[0]
        check(subject.format_ == "nifti", f"volume format {subject.format_!r}")

        # problem+json errors come back as typed Problems.
        missing = get_volume.sync(client=c, id="vol_does_not_exist")
        check(isinstance(missing, Problem) and missing.status == 404, f"get_volume (missing): {missing!r}")
        bad = create_job.sync(client=c, body=CreateJob(atlas_id="no-such-atlas", subject_volume_id=subject.id))
        check(isinstance(bad, Problem) and bad.status == 404, f"create_job (no atlas): {bad!r}")

        # No params, no preset: the atlas's defaults.
        job = create_job.sync(client=c, body=CreateJob(atlas_id=atlas.id, subject_volume_id=subject.id))
        check(isinstance(job, JobView), f"create_job: {job!r}")
        deadline = time.monotonic() + JOB_TIMEOUT_S
        while job.state not in (JobState.SUCCEEDED, JobState.FAILED, JobState.CANCELLED):
            check(time.monotonic() < deadline, f"job {job.id} still {job.state}")
            time.sleep(0.5)
            job = get_job.sync(client=c, id=job.id)
            check(isinstance(job, JobView), f"get_job: {job!r}")
        check(job.state == JobState.SUCCEEDED, f"job ended {job.state}: {job.error!r}")

        mesh = get_mesh.sync(client=c, id=job.id)
        check(isinstance(mesh, File), f"get_mesh: {mesh!r}")
        check(mesh.payload.read(64).startswith(b"# vtk DataFile"), "the mesh is not VTK legacy")

        quality = get_quality.sync(client=c, id=job.id)
        check(not isinstance(quality, Problem) and quality is not None, f"get_quality: {quality!r}")
        check(len(quality.to_dict()) > 0, "empty quality summary")

        # image/png and application/gzip are typed as files through tests/contract/client-config.yaml.
        preview = get_preview.sync(client=c, id=job.id, plane="axial")
        check(isinstance(preview, File) and preview.payload.read(8) == b"\x89PNG\r\n\x1a\n", f"preview: {preview!r}")
        field = get_displacement.sync(client=c, id=job.id)
        check(isinstance(field, File) and field.payload.read(2) == b"\x1f\x8b", f"displacement: {field!r}")
    print(f"client flow passed: atlas {atlas.id}, volume {subject.id}, job {job.id}")


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    main(*sys.argv[1:])

"""Contract: schemathesis 4.x against the live OpenAPI schema — no 5xx, no response outside the schema.

Runs last in this directory (file name), against the session's live server, with the
ids of a finished job and its cloud supplied as path parameters so that the result
endpoints answer 200 with real data and their bodies, media types and headers are
checked too.  ``DELETE`` gets an unknown id in both runs (``KEEP_JOBS``) so that it removes
no job of the session.
The checks are the ones that say "no server error" and "conforms to the schema";
``positive_data_acceptance`` is left out on purpose: a schema-valid body for
``POST /v1/clouds`` is any bytes, and most bytes are rightly refused (400/415/422).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import httpx

CHECKS = ",".join(
    [
        "not_a_server_error",
        "status_code_conformance",
        "content_type_conformance",
        "response_headers_conformance",
        "response_schema_conformance",
        "negative_data_rejection",
        "unsupported_method",
        "allow_header_conformance",
    ]
)
MAX_EXAMPLES = int(os.environ.get("VOLSEG_SCHEMATHESIS_EXAMPLES", "25"))


def _schemathesis(service, tmp_path: Path, config_text: str, mode: str) -> str:
    config = tmp_path / f"schemathesis-{mode}.toml"
    config.write_text(config_text)
    exe = Path(sys.executable).with_name("schemathesis")
    cmd = [
        str(exe),
        "--config-file",
        str(config),
        "--no-color",
        "run",
        f"{service.url}/openapi.json",
        "--checks",
        CHECKS,
        "--phases",
        "examples,coverage,fuzzing",
        "--mode",
        mode,
        "--max-examples",
        str(MAX_EXAMPLES),
        "--workers",
        "1",
        "--seed",
        "20250101",
        "--request-timeout",
        "30",
        "--generation-database",
        "none",
        "--suppress-health-check",
        "all",
    ]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=tmp_path)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"schemathesis ({mode}) failed (rc={proc.returncode}):\n{out[-12000:]}"
    summary = out[out.rfind("SUMMARY") :] if "SUMMARY" in out else out[-4000:]
    assert "generated" in summary, summary
    print(summary)
    return summary


#: ``DELETE`` never gets a real id: schemathesis reuses the ids it reads in responses (those of
#: ``GET /v1/jobs`` among them), and would remove the session's jobs that other tests read.
KEEP_JOBS = (
    "\n[[operations]]\n"
    'include-method = "DELETE"\n'
    'parameters = { "path.job_id" = "UnknownJobUnknownJob0000" }\n'
)


def test_openapi_contract_random_ids(service, first_job, tmp_path: Path):
    """Positive and negative data with generated ids (mostly 404/422: the error paths)."""
    _schemathesis(service, tmp_path, KEEP_JOBS, "all")
    assert httpx.get(f"{service.url}/v1/jobs/{first_job['job']['id']}").status_code == 200


def test_openapi_contract_real_results(service, first_job, dumbbell_cloud, tmp_path: Path):
    """Schema-valid requests on a finished job and its cloud: the 200 bodies, media types and headers."""
    job_id = first_job["job"]["id"]
    config = (
        "[parameters]\n"
        f'"path.job_id" = "{job_id}"\n'
        f'"path.cloud_id" = "{dumbbell_cloud["id"]}"\n' + KEEP_JOBS
    )
    _schemathesis(service, tmp_path, config, "positive")
    assert httpx.get(f"{service.url}/v1/jobs/{job_id}/labels").status_code == 200

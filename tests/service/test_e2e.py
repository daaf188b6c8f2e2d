"""End to end over HTTP against a live uvicorn and a real Celery worker."""

from __future__ import annotations

import io
import re
import time

import nrrd
import numpy as np
import plyfile

from volseg.io import cloud_id, read_cloud

import volseg_test_live as live  # noqa: E402  (loaded by tests/service/conftest.py)


def test_health_and_readiness(client, service):
    assert client.get("/healthz").json() == {"status": "ok"}
    r = client.get("/readyz")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ready" and body["workers"]
    assert body["broker"] == ("redis" if service.redis_url else "embedded")


def test_upload_describes_the_cloud(client, dumbbell, dumbbell_cloud):
    data, pts = dumbbell
    c = dumbbell_cloud
    assert c["id"] == cloud_id(pts)
    assert c["points"] == len(pts)
    assert np.allclose(c["bbox"]["min"], pts.min(axis=0)) and np.allclose(c["bbox"]["max"], pts.max(axis=0))
    r = client.get(f"/v1/clouds/{c['id']}")
    assert r.status_code == 200 and r.json() == c


def test_same_cloud_in_another_format_has_the_same_id(client, dumbbell, dumbbell_cloud):
    _, pts = dumbbell
    text = "\n".join(" ".join(repr(float(v)) for v in row) for row in pts).encode()
    r = client.post("/v1/clouds?format=xyz", content=text, headers={"Content-Type": "text/plain"})
    assert r.status_code == 201, r.text
    assert r.json()["id"] == dumbbell_cloud["id"]
    assert r.headers["location"] == f"/v1/clouds/{dumbbell_cloud['id']}"
    # raw body with a filename instead of a format hint
    r = client.post("/v1/clouds?filename=cloud.xyz", content=text, headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 201 and r.json()["id"] == dumbbell_cloud["id"]
    # the cloud is described as it was last uploaded (the same points, another file), then as the PLY again
    assert (r.json()["filename"], r.json()["format"]) == ("cloud.xyz", "xyz")
    assert client.get(f"/v1/clouds/{dumbbell_cloud['id']}").json() == r.json()
    data, _ = dumbbell
    r = client.post("/v1/clouds", files={"file": ("dumbbell.ply", data, "application/octet-stream")})
    assert r.status_code == 201 and (r.json()["filename"], r.json()["format"]) == ("dumbbell.ply", "ply")
    assert {**r.json(), "created_at": None} == {**dumbbell_cloud, "created_at": None}


def test_a_job_keeps_the_properties_and_name_of_the_upload_it_was_submitted_on(client):
    """The same points uploaded as XYZ, then as a PLY with an intensity: one cloud (one set of stages),
    but a job on the XYZ upload gives a labels.ply without intensities, named after it, and one on the
    PLY upload the intensities and the PLY's name — the upload current when the job was submitted."""
    from volseg.shapes import dumbbell

    pts = dumbbell(1200, seed=75)
    intensity = np.random.default_rng(75).random(len(pts)).astype(np.float32)
    xyz = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()).encode()

    jobs = {}
    for name, data in (("scan.xyz", xyz), ("scan-intensity.ply", live.ply_bytes(pts, intensity=intensity))):
        r = client.post("/v1/clouds", files={"file": (name, data)})
        assert r.status_code == 201, r.text
        cloud = r.json()
        assert cloud["id"] == cloud_id(pts) and cloud["filename"] == name
        assert cloud["properties"] == ([] if name.endswith(".xyz") else ["x", "y", "z", "intensity"])
        assert client.get(f"/v1/clouds/{cloud['id']}").json() == cloud
        r = client.post("/v1/jobs", json={"cloud_id": cloud["id"], "spec": live.SMALL_SPEC})
        assert r.status_code == 202, r.text
        jobs[name] = r.json()["id"]
    for name, jid in jobs.items():
        job, _ = live.wait_job(client, jid)
        assert job["status"] == "succeeded", job
        r = client.get(f"/v1/jobs/{jid}/labels.ply")
        stem = name.rsplit(".", 1)[0]
        assert r.headers["content-disposition"] == f'attachment; filename="{stem}-2-regions.ply"'
        vertex = plyfile.PlyData.read(io.BytesIO(r.content))["vertex"].data
        assert len(vertex) == len(pts)
        if name.endswith(".xyz"):
            assert "intensity" not in vertex.dtype.names
        else:
            np.testing.assert_array_equal(vertex["intensity"], intensity)


def test_first_job_segments_the_dumbbell(client, dumbbell, first_job):
    _, pts = dumbbell
    job = first_job["job"]
    assert first_job["response"].headers["location"] == f"/v1/jobs/{job['id']}"
    assert re.fullmatch(r"[A-Za-z0-9_-]{22,}", job["id"])
    for stage in ("density", "eigensolve", "segmentation"):
        st = job["stages"][stage]
        assert st["status"] == "succeeded" and st["cached"] is False and st["seconds"] > 0, (stage, st)
    assert job["progress"] == 1.0 and job["error"] is None
    progress = [j["progress"] for j in first_job["seen"]]
    assert progress == sorted(progress), "progress went back"
    assert any(0 < p < 1 for p in progress), "no intermediate progress was visible"
    r = client.get(f"/v1/jobs/{job['id']}/labels")
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")
    labels = np.array(r.json()["labels"])
    assert labels.shape == (len(pts),)
    assert set(np.unique(labels)) == {0, 1}
    agreement = live.matched_agreement(labels, (pts[:, 0] > 0).astype(int))
    assert agreement >= 0.95, agreement


def test_segmentation_summary_matches_the_labels(client, dumbbell, first_job):
    """GET /v1/jobs/{id}/segmentation: regions with the point counts of the labels, clean-up and refinement."""
    _, pts = dumbbell
    job = first_job["job"]
    assert job["links"]["segmentation"] == f"/v1/jobs/{job['id']}/segmentation"
    r = client.get(job["links"]["segmentation"])
    assert r.status_code == 200, r.text
    seg = r.json()
    labels = np.array(client.get(f"/v1/jobs/{job['id']}/labels").json()["labels"])
    counts = np.bincount(labels)
    assert [g["label"] for g in seg["regions"]] == list(range(counts.size))
    assert [g["points"] for g in seg["regions"]] == counts.tolist()
    assert sum(g["nodes"] for g in seg["regions"]) > len(pts) // 2  # Ω has nodes around every point
    assert seg["parts"] == sum(g["parts"] for g in seg["regions"]) >= counts.size
    assert seg["modes"] == [1] and seg["algorithm"] == "paper" and seg["iterations"] > 0
    assert seg["cleanup"]["enabled"] is True and seg["cleanup"]["min_points"] == int(np.ceil(0.01 * len(pts)))
    refine = seg["refine"]  # the dumbbell's shell is closed: its boundary was refined
    assert refine["enabled"] and refine["applied"] and refine["pairs"] == 1 and refine["hops"] == 4
    assert refine["moved_nodes"] >= 0 and seg["seconds"] > 0
    thickness = seg["thickness"]  # two regions: Algorithm 1, eigenfunctions only
    assert thickness["enabled"] and not thickness["applied"] and "Algorithm" in thickness["reason"]
    assert thickness["measure"] == "local" and thickness["weight"] == 3.0 and thickness["smoothing"] == 20
    # two regions asked for: the part merge (automatic K only) is off and merged nothing
    assert seg["part_merge"] == {"enabled": False, "applied": False, "merged": 0}
    assert seg["sub_parts"] == {"enabled": False, "applied": False, "added": 0}
    # the dumbbell is one object, sampled without gaps: Ω is one piece
    assert seg["omega_pieces"] == {"pieces": 1, "pieces_as_regions": 1, "largest_fraction": 1.0}
    assert seg["fixed_k"] is None  # Algorithm 1: no recursive splits to reach K by
    assert seg["regions_requested"] == 2 and seg["regions_short"] is None  # and both regions are there
    # two balls of some 1500 points each: no region below the size that is merged away
    assert seg["small_regions"] == {"min_points": 8, "merged": 0, "merged_points": 0, "merged_nodes": 0}


def test_a_given_k_is_the_automatic_partition_merged_or_as_it_is(client, dumbbell_cloud, first_job):
    """Recursive splits for a given K start from the automatic partition (fixed_k 'from-auto'): asking for
    the count the automatic job found gives its labels, one region fewer merges two of its regions."""
    def run(segmentation):
        spec = dict(live.SMALL_SPEC, segmentation=segmentation)
        r = client.post("/v1/jobs", json={"cloud_id": dumbbell_cloud["id"], "spec": spec})
        assert r.status_code == 202, r.text
        job, _ = live.wait_job(client, r.json()["id"])
        assert job["status"] == "succeeded", job
        seg = client.get(f"/v1/jobs/{job['id']}/segmentation").json()
        return np.array(client.get(f"/v1/jobs/{job['id']}/labels").json()["labels"]), seg

    auto, auto_seg = run({"regions": "auto"})
    k = int(np.unique(auto).size)
    assert k >= 3 and auto_seg["fixed_k"] is None and auto_seg["stop_reason"] == "auto"
    same, same_seg = run({"regions": k, "algorithm": "recursive"})
    assert np.array_equal(same, auto) and same_seg["stop_reason"] == "regions"
    assert same_seg["fixed_k"] == {"mode": "from-auto", "auto_regions": k, "merged": 0, "added": 0, "fallback": None,
                                 "final_splits": 0}
    fewer, fewer_seg = run({"regions": k - 1, "algorithm": "recursive"})
    assert np.unique(fewer).size == k - 1 and fewer_seg["fixed_k"]["merged"] == 1
    assert all(np.unique(fewer[auto == r]).size == 1 for r in range(k))  # every automatic region kept whole
    _, old_seg = run({"regions": k, "algorithm": "recursive", "fixed_k": "hierarchy"})
    assert old_seg["fixed_k"] == {"mode": "hierarchy", "final_splits": 0}
    assert auto_seg["regions_requested"] == "auto" and same_seg["regions_requested"] == k
    assert auto_seg["regions_short"] is None and same_seg["regions_short"] is None
    # a K the cloud cannot hold with regions of at least 200 points: as many as it can, and the job says why
    many, many_seg = run({"regions": 64, "algorithm": "recursive", "min_region_points": 200})
    found = np.unique(many).size
    assert many_seg["regions_requested"] == 64 and found == len(many_seg["regions"]) < 64
    assert many_seg["regions_short"]["requested"] == 64 and many_seg["regions_short"]["found"] == found
    assert many_seg["regions_short"]["reason"].startswith("no region could be split further into parts of at least 200")
    assert np.bincount(many).min() >= 200


def test_second_job_reuses_density_and_eigensolve(client, dumbbell_cloud, first_job):
    spec = dict(live.SMALL_SPEC, segmentation={"regions": 2, "modes": [1, 2]})
    r = client.post("/v1/jobs", json={"cloud_id": dumbbell_cloud["id"], "spec": spec})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    assert job["stages"]["density"]["cached"] is True
    assert job["stages"]["eigensolve"]["cached"] is True
    assert job["stages"]["segmentation"]["cached"] is False
    first = first_job["job"]["stages"]
    # the stage's own time, not the wall clock of the polls (which a warm worker makes as short for the
    # first job as for this one): the eigensolve was read back, not recomputed
    assert job["stages"]["eigensolve"]["seconds"] < 0.1 * first["eigensolve"]["seconds"]


def test_identical_job_is_fully_cached(client, dumbbell, dumbbell_cloud, first_job):
    """The one-shot multipart form (cloud + spec) of the first job: every stage comes from the cache."""
    import json

    data, _ = dumbbell
    r = client.post(
        "/v1/jobs",
        files={"cloud": ("dumbbell.ply", data, "application/octet-stream")},
        data={"spec": json.dumps(live.SMALL_SPEC)},
    )
    assert r.status_code == 202, r.text
    assert r.json()["cloud_id"] == dumbbell_cloud["id"]
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded"
    assert all(job["stages"][s]["cached"] is True for s in ("density", "eigensolve", "segmentation"))
    a = client.get(f"/v1/jobs/{job['id']}/labels").json()
    b = client.get(f"/v1/jobs/{first_job['job']['id']}/labels").json()
    assert a == b


def test_label_formats(client, first_job):
    jid = first_job["job"]["id"]
    labels = np.array(client.get(f"/v1/jobs/{jid}/labels").json()["labels"])
    r = client.get(f"/v1/jobs/{jid}/labels?format=npy")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    assert np.array_equal(np.load(io.BytesIO(r.content), allow_pickle=False), labels)
    r = client.get(f"/v1/jobs/{jid}/labels?format=csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = r.text.strip().splitlines()
    assert rows[0] == "index,label" and len(rows) == len(labels) + 1
    assert [int(x.split(",")[1]) for x in rows[1:]] == labels.tolist()


def test_labelled_ply_download(client, dumbbell, first_job):
    _, pts = dumbbell
    jid = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{jid}/labels.ply")
    assert r.status_code == 200
    cd = r.headers["content-disposition"]
    assert cd.startswith("attachment;")
    m = re.search(r'filename="([^"]+)"', cd)
    assert m and m.group(1).endswith(".ply") and m.group(1).startswith("dumbbell")
    ply = plyfile.PlyData.read(io.BytesIO(r.content))
    v = ply["vertex"].data
    assert len(v) == len(pts)
    assert {"x", "y", "z", "label", "red", "green", "blue"} <= set(v.dtype.names)
    assert np.allclose(np.stack([v["x"], v["y"], v["z"]], axis=1), pts)
    labels = client.get(f"/v1/jobs/{jid}/labels").json()["labels"]
    assert v["label"].tolist() == labels
    ascii_ply = client.get(f"/v1/jobs/{jid}/labels.ply?encoding=ascii")
    assert ascii_ply.content.startswith(b"ply\nformat ascii")


def test_raw_uploads_are_read_by_their_content_type_or_their_content(client):
    """Each format as a raw body without a filename: its Content-Type, or sniffing, picks the reader."""
    import laspy
    import trimesh

    from volseg.shapes import dumbbell

    pts = np.round(dumbbell(600, seed=12) * 64) / 64  # exact in float32 and in a LAS of scale 1/64
    mesh = trimesh.Trimesh(vertices=pts, faces=np.arange(600).reshape(-1, 3), process=False)
    header = laspy.LasHeader(point_format=0, version="1.2")
    header.scales, header.offsets = np.full(3, 1 / 64), np.zeros(3)
    scan = laspy.LasData(header)
    scan.x, scan.y, scan.z = pts.T
    las = io.BytesIO()
    scan.write(las)
    rows = "\n".join(" ".join(repr(float(v)) for v in p) + " 0.5" for p in pts)
    ptx_head = "\n".join(["200", "3", "0 0 0", "1 0 0", "0 1 0", "0 0 1", "1 0 0 0", "0 1 0 0", "0 0 1 0", "0 0 0 1"])
    off = ("OFF\n600 0 0\n" + "\n".join(" ".join(repr(float(v)) for v in p) for p in pts)).encode()
    bodies = [
        ("application/x-ply", live.ply_bytes(pts), "ply"),
        ("model/off", off, "off"),
        ("model/obj", mesh.export(file_type="obj", digits=12).encode(), "obj"),
        ("model/stl", mesh.export(file_type="stl"), "stl"),
        ("application/vnd.las", las.getvalue(), "las"),
        ("text/plain", mesh.export(file_type="obj", digits=12).encode(), "obj"),  # sniffed
        ("application/octet-stream", mesh.export(file_type="stl_ascii").encode(), "stl"),  # sniffed
        ("application/octet-stream", live.e57_of_points(pts), "e57"),  # sniffed
        ("text/plain", f"600\n{rows}\n".encode(), "pts"),  # sniffed by its count line
        ("text/plain", f"{ptx_head}\n{rows}\n".encode(), "ptx"),  # by its two count lines
    ]
    # one cloud, so one id - but an OBJ's and an STL's 200 triangles make them one mesh, another cloud; the
    # view describes the upload (its format) and the id the points read: a wrong reader would refuse the
    # body or read other points or faces
    mesh_id = cloud_id(pts, mesh.faces)
    for media, body, fmt in bodies:
        r = client.post("/v1/clouds", content=body, headers={"Content-Type": media})
        assert r.status_code == 201, (media, r.text)
        expected = (mesh_id if fmt in ("obj", "stl") else cloud_id(pts), fmt)
        assert (r.json()["id"], r.json()["format"]) == expected, media
    r = client.post("/v1/clouds", content=b"v 0 0 0\nv 1 0 0\nv zero 1 0\n", headers={"Content-Type": "model/obj"})
    assert r.status_code == 400 and r.json()["where"] == "line 3"


def test_a_laz_scan_is_segmented_and_keeps_its_dimensions_in_the_labelled_ply(client):
    """A LAZ from laspy (as a scanner's software writes it) through the whole service."""
    import laspy

    from volseg.shapes import dumbbell

    pts = dumbbell(1500, seed=11) * 20 + [512_000.0, 4_300_000.0, 250.0]  # metres in a map projection
    header = laspy.LasHeader(point_format=3, version="1.2")
    header.scales, header.offsets = np.full(3, 1e-3), np.floor(pts.min(axis=0))
    scan = laspy.LasData(header)
    scan.x, scan.y, scan.z = pts.T
    scan.intensity = np.arange(len(pts)) % 4096
    scan.classification = np.where(pts[:, 0] > 512_000.0, 6, 2)
    buffer = io.BytesIO()
    scan.write(buffer, do_compress=True)
    r = client.post("/v1/clouds", files={"file": ("survey.laz", buffer.getvalue(), "application/vnd.laszip")})
    assert r.status_code == 201, r.text
    cloud = r.json()
    stored = np.stack([np.asarray(scan.x), np.asarray(scan.y), np.asarray(scan.z)], axis=1)
    assert cloud["format"] == "laz" and cloud["points"] == len(pts) and cloud["id"] == cloud_id(stored)
    assert {"intensity", "classification", "gps_time", "red"} <= set(cloud["properties"])
    r = client.post("/v1/jobs", json={"cloud_id": cloud["id"], "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    ply = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply").content))
    v = ply["vertex"].data
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], axis=1), stored)
    np.testing.assert_array_equal(v["intensity"], np.asarray(scan.intensity))
    np.testing.assert_array_equal(v["classification"], np.asarray(scan.classification))
    assert live.matched_agreement(v["label"], (pts[:, 0] > 512_000.0).astype(int)) > 0.95


def test_a_cad_stl_is_segmented_on_its_faces_not_its_corners(client):
    """A CAD export's vertices are its corners: the service adds points on the faces (after the
    vertices, marked in the labelled PLY) and splits the dumbbell at its bar; with ?mesh=vertices the
    cloud is the 24 corners."""
    data, corners = live.cad_dumbbell_stl()
    r = client.post("/v1/clouds", files={"file": ("bracket.stl", data, "model/stl")})
    assert r.status_code == 201, r.text
    cloud = r.json()
    mesh = cloud["mesh"]
    assert mesh["triangles"] == 36 and mesh["faces_unread"] is None and mesh["gap_share"] > 0.9
    assert cloud["points"] == corners + mesh["surface_samples"] and mesh["surface_samples"] > 1500
    assert "sampled" in cloud["properties"]
    assert mesh["faces_stored"] is True
    assert client.get(f"/v1/clouds/{cloud['id']}").json()["mesh"] == mesh
    r = client.post("/v1/jobs", json={"cloud_id": cloud["id"], "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    labels = np.asarray(client.get(f"/v1/jobs/{job['id']}/labels").json()["labels"])
    v = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply").content))["vertex"].data
    assert len(labels) == len(v) == cloud["points"]
    np.testing.assert_array_equal(v["label"], labels)
    np.testing.assert_array_equal(v["sampled"], np.repeat([0, 1], [corners, mesh["surface_samples"]]))
    # two regions, one block each (the bar may go either way), on the corners and on the faces alike
    blocks = np.abs(v["x"]) >= 1.0
    assert live.matched_agreement(labels[blocks], (v["x"][blocks] > 0).astype(int)) > 0.99
    assert live.matched_agreement(labels[:corners][blocks[:corners]], (v["x"][:corners][blocks[:corners]] > 0)) == 1.0

    # the labelled mesh: the STL's triangles over its corners, each with its corners' majority label
    read = read_cloud(data, "stl")
    ply = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply").content))
    faces = np.stack(ply["face"].data["vertex_indices"])
    np.testing.assert_array_equal(faces, read.faces)
    majority = [np.bincount(row).argmax() if len(set(row)) < 3 else row[0] for row in labels[faces]]
    np.testing.assert_array_equal(ply["face"].data["label"], majority)
    assert set(majority) == {0, 1}  # both blocks' faces
    r = client.get(f"/v1/jobs/{job['id']}/face-labels")
    assert r.status_code == 200 and r.json()["labels"] == majority
    r = client.get(f"/v1/jobs/{job['id']}/face-labels?format=npy")
    assert r.headers["content-disposition"] == f'attachment; filename="face-labels-{job["id"]}.npy"'
    np.testing.assert_array_equal(np.load(io.BytesIO(r.content), allow_pickle=False), majority)
    r = client.get(f"/v1/jobs/{job['id']}/face-labels?format=csv")
    assert r.text.splitlines()[:2] == ["index,label", f"0,{majority[0]}"] and len(r.text.splitlines()) == 37
    ascii_ply = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply?encoding=ascii").content))
    assert ascii_ply.text and list(ascii_ply["face"].data["label"]) == majority
    import trimesh

    labelled = trimesh.load(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply").content), file_type="ply",
                            process=False)
    assert isinstance(labelled, trimesh.Trimesh) and len(labelled.faces) == 36

    r = client.post("/v1/clouds?mesh=vertices", files={"file": ("bracket.stl", data, "model/stl")})
    assert r.status_code == 201, r.text
    assert r.json()["points"] == corners and r.json()["mesh"] is None and r.json()["id"] != cloud["id"]
    assert r.json()["id"] == cloud_id(read.points[:corners])
    r = client.post("/v1/clouds?mesh=faces", files={"file": ("bracket.stl", data, "model/stl")})
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "mesh"


def test_every_operation_on_a_job_is_linked_from_its_submission(client):
    """OpenAPI links from POST /v1/jobs's 202 to every operation that takes a job_id (the stateful fuzz
    follows them; an endpoint left out would not be reached)."""
    schema = client.get("/openapi.json").json()
    on_a_job = {op["operationId"] for path, ops in schema["paths"].items() if "{job_id}" in path
                for op in ops.values()}
    links = schema["paths"]["/v1/jobs"]["post"]["responses"]["202"]["links"]
    assert {link["operationId"] for link in links.values()} == on_a_job
    assert {"get_face_labels", "get_segmentation", "get_labels_ply"} <= on_a_job


def test_a_point_clouds_job_has_no_face_labels(client, first_job):
    jid = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{jid}/face-labels")
    assert r.status_code == 404 and r.json()["code"] == "no_faces", r.text
    assert f"/v1/jobs/{jid}/labels" in r.json()["detail"]
    ply = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{jid}/labels.ply").content))
    assert [e.name for e in ply.elements] == ["vertex"] and ply.comments == ["volseg labelled point cloud"]


def test_a_mesh_stored_before_faces_were_kept_says_so_and_answers_no_faces(client, service):
    """A mesh cloud stored by an earlier volseg (points and `mesh`, no faces): its `mesh.faces_stored`
    is false, its jobs run, `face-labels` answers 404 `no_faces` and `labels.ply` is its points alone."""
    data, corners = live.cad_dumbbell_stl()
    new = client.post("/v1/clouds", files={"file": ("bracket.stl", data, "model/stl")}).json()
    old_id = live.store_as_before_faces(service.store, new["id"])
    assert old_id != new["id"]
    old = client.get(f"/v1/clouds/{old_id}").json()
    assert old["mesh"] == {**new["mesh"], "faces_stored": False} and old["points"] == new["points"]
    r = client.post("/v1/jobs", json={"cloud_id": old_id, "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    r = client.get(f"/v1/jobs/{job['id']}/face-labels")
    assert r.status_code == 404 and r.json()["code"] == "no_faces", r.text
    ply = plyfile.PlyData.read(io.BytesIO(client.get(f"/v1/jobs/{job['id']}/labels.ply").content))
    assert [e.name for e in ply.elements] == ["vertex"] and len(ply["vertex"].data) == new["points"]


def test_a_cloud_stored_before_uploads_were_kept_keeps_its_name_and_properties(client, service):
    """A cloud an earlier volseg stored (its properties, file name and format in the cloud itself, no
    upload recorded) is described and labelled as it was; uploaded again, as this upload."""
    from volseg.shapes import dumbbell

    pts = dumbbell(1100, seed=76)
    props = np.empty(len(pts), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"), ("intensity", "<f4")])
    for i, c in enumerate("xyz"):
        props[c] = pts[:, i]
    props["intensity"] = np.random.default_rng(76).random(len(pts))
    cid = live.store_as_before_uploads(service.store, pts, props, "survey.ply")
    old = client.get(f"/v1/clouds/{cid}").json()
    assert (old["filename"], old["format"], old["properties"]) == ("survey.ply", "ply", ["x", "y", "z", "intensity"])
    r = client.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC})
    assert r.status_code == 202, r.text
    job, _ = live.wait_job(client, r.json()["id"])
    assert job["status"] == "succeeded", job
    r = client.get(f"/v1/jobs/{job['id']}/labels.ply")
    assert r.headers["content-disposition"] == 'attachment; filename="survey-2-regions.ply"'
    np.testing.assert_array_equal(plyfile.PlyData.read(io.BytesIO(r.content))["vertex"].data["intensity"],
                                  props["intensity"])
    xyz = "".join(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist()).encode()
    again = client.post("/v1/clouds", files={"file": ("survey.xyz", xyz)}).json()
    assert again["id"] == cid and (again["filename"], again["format"], again["properties"]) == ("survey.xyz", "xyz", [])


def test_eigenvalues(client, first_job):
    jid = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{jid}/eigenvalues")
    assert r.status_code == 200
    body = r.json()
    ev = np.array(body["eigenvalues"])
    assert len(ev) == live.SMALL_SPEC["eigen"]["k"]
    assert abs(ev[0]) < 1e-6 and np.all(np.diff(ev) >= -1e-9) and ev[1] > 0
    assert set(body["grid"]) == {"origin", "spacing", "shape"}


def test_eigenfunction_volume_npy_and_nrrd(client, first_job):
    jid = first_job["job"]["id"]
    grid = client.get(f"/v1/jobs/{jid}/eigenvalues").json()["grid"]
    r = client.get(f"/v1/jobs/{jid}/eigenfunctions/1")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-npy"
    vol = np.load(io.BytesIO(r.content), allow_pickle=False)
    shape = tuple(int(v) for v in r.headers["x-grid-shape"].split(","))
    origin = [float(v) for v in r.headers["x-grid-origin"].split(",")]
    spacing = float(r.headers["x-grid-spacing"])
    assert vol.shape == shape == tuple(grid["shape"])
    assert np.allclose(origin, grid["origin"]) and np.isclose(spacing, grid["spacing"])
    inside = np.isfinite(vol)
    assert 0 < inside.sum() < vol.size  # Ω is a shell: NaN outside
    assert np.nanstd(vol) > 0

    r = client.get(f"/v1/jobs/{jid}/eigenfunctions/1?format=nrrd")
    assert r.status_code == 200 and r.headers["content-type"] == "application/x-nrrd"
    assert r.headers["x-grid-shape"] == ",".join(map(str, shape))
    import tempfile

    with tempfile.NamedTemporaryFile(suffix=".nrrd") as fh:
        fh.write(r.content)
        fh.flush()
        data, header = nrrd.read(fh.name, index_order="F")
    assert data.shape == shape
    assert np.allclose(header["space origin"], origin)
    assert np.allclose(np.diag(header["space directions"]), spacing)
    assert np.array_equal(np.isnan(data), ~inside) and np.allclose(data[inside], vol[inside])


def test_eigenfunction_at_points(client, dumbbell, first_job):
    _, pts = dumbbell
    jid = first_job["job"]["id"]
    r = client.get(f"/v1/jobs/{jid}/eigenfunctions/1/points")
    assert r.status_code == 200
    body = r.json()
    values = np.array(body["values"], dtype=float)
    assert body["mode"] == 1 and values.shape == (len(pts),)
    # the first non-constant mode separates the two balls: its sign follows x
    agree = np.mean(np.sign(values) == np.sign(pts[:, 0]))
    assert max(agree, 1 - agree) > 0.9
    r = client.get(f"/v1/jobs/{jid}/eigenfunctions/1/points?format=npy")
    assert np.allclose(np.load(io.BytesIO(r.content)), values)
    r = client.get(f"/v1/jobs/{jid}/eigenfunctions/{live.SMALL_SPEC['eigen']['k']}")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"


def test_cancel_then_delete(client):
    """A job on a new cloud, cancelled at once: status cancelled; then DELETE removes it (404 after)."""
    data, _ = live.dumbbell_ply(1500, seed=7)
    cid = client.post("/v1/clouds", files={"file": ("other.ply", data)}).json()["id"]
    r = client.post("/v1/jobs", json={"cloud_id": cid, "spec": live.SMALL_SPEC})
    jid = r.json()["id"]
    r = client.delete(f"/v1/jobs/{jid}")
    assert r.status_code in (200, 204), r.text
    if r.status_code == 200:
        assert r.json()["status"] == "cancelled"
        time.sleep(1.0)
        job = client.get(f"/v1/jobs/{jid}").json()
        assert job["status"] == "cancelled"
        r = client.get(f"/v1/jobs/{jid}/labels")
        assert r.status_code == 409 and r.json()["code"] == "job_cancelled"
        assert client.delete(f"/v1/jobs/{jid}").status_code == 204
    assert client.get(f"/v1/jobs/{jid}").status_code == 404


def test_delete_finished_job_keeps_the_cache(client, dumbbell_cloud, first_job):
    r = client.post("/v1/jobs", json={"cloud_id": dumbbell_cloud["id"], "spec": live.SMALL_SPEC})
    job, _ = live.wait_job(client, r.json()["id"])
    assert client.delete(f"/v1/jobs/{job['id']}").status_code == 204
    assert client.get(f"/v1/jobs/{job['id']}").status_code == 404
    assert client.get(f"/v1/jobs/{first_job['job']['id']}/labels").status_code == 200

"""OGC API – Processes end to end with OWSLib's `Processes` client (from PyPI), as a user
would: landing page, conformance, process list, description, asynchronous execution, polling,
results (the document, one output, the raw form), dismiss, and the OGC exceptions.

    python owslib_flow.py BASE_URL RUN_JSON [TOKEN]

RUN_JSON is a simulated run (`sdpgd simulate`); it is uploaded with plain HTTP (runs are this
service's extension, not OGC), then the `smoother` process is executed on it through OWSLib.
"""

import json
import sys
import time

import requests
from owslib.ogcapi.processes import Processes

base, run_path = sys.argv[1], sys.argv[2]
token = sys.argv[3] if len(sys.argv) > 3 else None
auth = {"Authorization": f"Bearer {token}"} if token else {}
checks = 0


def check(cond, what):
    global checks
    if not cond:
        raise SystemExit(f"FAIL: {what}")
    checks += 1
    print(f"ok: {what}")


CORE = "http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/core"
EXC = "http://www.opengis.net/def/exceptions/ogcapi-processes-1/1.0/"

p = Processes(base, headers=dict(auth))

# Landing page: the links a client follows.
rels = {l["rel"] for l in p.links}
for rel in ["service-desc", "http://www.opengis.net/def/rel/ogc/1.0/conformance",
            "http://www.opengis.net/def/rel/ogc/1.0/processes", "http://www.opengis.net/def/rel/ogc/1.0/job-list"]:
    check(rel in rels, f"landing page links {rel}")
desc = next(l for l in p.links if l["rel"] == "service-desc")
doc = requests.get(requests.compat.urljoin(base + "/", desc["href"]), timeout=30).json()
check(doc.get("openapi", "").startswith("3."), "service-desc is an OpenAPI document")
# OWSLib's api() follows only an OpenAPI 3.0 service-desc link; the 3.0 form must be a valid 3.0
# document with the same operations.
api = p.api()
check(api.get("openapi", "").startswith("3.0"), f"OWSLib's api() finds the OpenAPI 3.0 document ({api.get('openapi')})")
from openapi_spec_validator import validate
from openapi_spec_validator.validation.exceptions import OpenAPIValidationError
try:
    validate(api)
    valid = "valid"
except OpenAPIValidationError as e:
    valid = f"invalid: {str(e)[:400]}"
check(valid == "valid", f"the 3.0 document validates with openapi-spec-validator ({valid})")
check(sorted(api["paths"]) == sorted(doc["paths"]), "the 3.0 and 3.1 documents list the same paths")

conf = p.conformance()
for c in ["core", "ogc-process-description", "json", "job-list", "dismiss"]:
    check(f"http://www.opengis.net/spec/ogcapi-processes-1/1.0/conf/{c}" in conf["conformsTo"], f"conformance declares {c}")

procs = p.processes()
ids = [x["id"] for x in procs]
check({"sdpgd", "smoother", "sonar-slam"} <= set(ids), f"processes listed: {ids}")
check(all("async-execute" in x["jobControlOptions"] for x in procs), "every process runs asynchronously")

d = p.process("smoother")
check(set(d["inputs"]) >= {"problem", "run"}, f"description has inputs: {sorted(d['inputs'])}")
check(all("schema" in v for v in d["inputs"].values()), "every input has a JSON Schema")
check({"theta", "predicted"} <= set(d["outputs"]), f"description has outputs: {sorted(d['outputs'])}")
check(all("schema" in v for v in d["outputs"].values()), "every output has a JSON Schema")

# A run to work on (our extension: plain HTTP).
with open(run_path) as f:
    run = json.load(f)
r = requests.post(f"{base}/runs", json=run, headers=auth, timeout=60)
check(r.status_code == 201, f"run uploaded ({r.status_code} {r.text[:200]})")
run_id = r.json()["id"]

# Execute asynchronously (OWSLib sends `response: document` and Prefer: respond-async).
status = p.execute("smoother", inputs={"run": run_id}, async_=True)
check(status.get("status") in ("accepted", "running", "successful"), f"execute accepted: {status.get('status')}")
check(p.response_headers.get("Preference-Applied") == "respond-async", "Preference-Applied: respond-async")
loc = p.response_headers.get("Location", "")
job_id = status["jobID"]
check(loc.endswith(f"/jobs/{job_id}"), f"Location names the job ({loc})")

# Results before the end are `result-not-ready` (if we are quick enough to see it).
r = requests.get(f"{base}/jobs/{job_id}/results", headers=auth, timeout=30)
if r.status_code == 404:
    check(r.json()["type"] == EXC + "result-not-ready", "results before the end: result-not-ready")

t0 = time.time()
while True:
    st = p._request(path=f"jobs/{job_id}")
    if st["status"] in ("successful", "failed", "dismissed"):
        break
    if time.time() - t0 > 300:
        raise SystemExit(f"FAIL: job {job_id} not finished after 300 s: {st}")
    time.sleep(0.5)
check(st["status"] == "successful", f"job successful: {st.get('message')}")
check(any(l["rel"] == "http://www.opengis.net/def/rel/ogc/1.0/results" for l in st["links"]), "status links its results")

jobs = p._request(path="jobs")["jobs"]
check(job_id in [j["jobID"] for j in jobs], "job listed")
jobs = requests.get(f"{base}/jobs", params=[("status", "running"), ("status", "successful"), ("type", "process")],
                    headers=auth, timeout=30).json()["jobs"]
check(job_id in [j["jobID"] for j in jobs], "job listed by repeated status and type")

res = p._request(path=f"jobs/{job_id}/results")
check(set(res) <= set(d["outputs"]) and {"theta", "predicted"} <= set(res), f"results keyed by output id: {sorted(res)}")
theta = p._request(path=f"jobs/{job_id}/results/theta")
check(theta == res["theta"], "one output by id is the document's")
n_t = len(theta)
check(n_t > 0 and all(isinstance(row, list) for row in theta), f"θ has {n_t} steps")

# The raw form: one output's value itself.
status = p.execute("smoother", inputs={"run": run_id}, outputs={"predicted": {"transmissionMode": "value"}},
                   response="raw", async_=True)
raw_id = status["jobID"]
while p._request(path=f"jobs/{raw_id}")["status"] not in ("successful", "failed", "dismissed"):
    time.sleep(0.5)
raw = p._request(path=f"jobs/{raw_id}/results")
check(isinstance(raw, list) and len(raw) == n_t, "response raw: the predicted outputs themselves")

# Exceptions.
r = requests.get(f"{base}/jobs/00000000-0000-0000-0000-000000000000", headers=auth, timeout=30)
check(r.status_code == 404 and r.json()["type"] == EXC + "no-such-job", "unknown job: no-such-job")
r = requests.get(f"{base}/processes/nope", headers=auth, timeout=30)
check(r.status_code == 404 and r.json()["type"] == EXC + "no-such-process", "unknown process: no-such-process")
r = requests.post(f"{base}/processes/smoother/execution", json={"inputs": {"run": run_id}, "response": "inline"}, headers=auth, timeout=30)
check(r.status_code == 400 and r.json()["field"] == "response", "a bad `response` is 400 naming it")

# Dismiss.
r = requests.delete(f"{base}/jobs/{raw_id}", headers=auth, timeout=30)
check(r.status_code == 200 and r.json()["status"] == "dismissed", "dismiss answers dismissed")
r = requests.get(f"{base}/jobs/{raw_id}", headers=auth, timeout=30)
check(r.status_code == 404, "a dismissed job is gone")

print(f"OWSLib flow: {checks} checks passed")

"""schemathesis hooks of tests/schemathesis/run.sh (loaded through SCHEMATHESIS_HOOKS).

The bearer token is an RFC 6750 §2.1 `b64token` (letters, digits, `-._~+/`, then `=` padding).
schemathesis 4.3.2 draws the value of an `http` / `bearer` security scheme from any Latin-1 text
(`Bearer <text>`, control characters included), which is not a valid HTTP field value
(RFC 9110 §5.5); hyper refuses such a request with a bare `400` and no body before any
application code runs, so those findings are about the generator, not the API. Drawing the
token from the b64token grammar keeps every wrong token a well-formed request, which the
service must answer 401 (application/problem+json, WWW-Authenticate: Bearer), as documented.
"""
import schemathesis
from hypothesis import strategies as st

B64TOKEN = r"\A[A-Za-z0-9\-._~+/]+=*\Z"

schemathesis.openapi.format("_bearer_auth", st.from_regex(B64TOKEN).map("Bearer {}".format))

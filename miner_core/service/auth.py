"""The bearer token of the write endpoints (``SHAPEMINER_API_TOKEN``).

No token configured: every write answers 403 (writes disabled). A missing or wrong token: 401 with
``WWW-Authenticate: Bearer``. Tokens are compared in constant time.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

bearer = HTTPBearer(auto_error=False, description="SHAPEMINER_API_TOKEN; writes are disabled when it is unset.")


def require_writer(
    request: Request, credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer)]
) -> None:
    """FastAPI dependency of the write endpoints (see the module docstring)."""
    token = request.app.state.ctx.settings.api_token
    expected = token.get_secret_value() if token is not None else ""
    if not expected:
        raise HTTPException(403, "writes are disabled: no API token is configured")
    given = credentials.credentials if credentials is not None else ""
    if not given or not hmac.compare_digest(given.encode(), expected.encode()):
        raise HTTPException(401, "missing or wrong bearer token", headers={"WWW-Authenticate": "Bearer"})

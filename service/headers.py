"""Request headers that must come at most once.

Two `Authorization` or `Content-Type` headers make a request mean two things:
a proxy, an audit log or another framework may take the other one (the last,
where Starlette reads the first). Such a request is refused with 400 naming
the header, as a repeated JSON key or query parameter is refused, rather than
answered under a guess. (A repeated `Content-Length` never reaches the app:
the HTTP parser refuses it.)
"""

from __future__ import annotations

from fastapi import HTTPException
from starlette.datastructures import Headers


def single_header(headers: Headers, name: str) -> str | None:
    """The value of header `name` (lower case), None without one; 400 if it comes twice."""
    values = headers.getlist(name)
    if len(values) > 1:
        title = "-".join(part.capitalize() for part in name.split("-"))
        raise HTTPException(400, f"the {title} header is given {len(values)} times: a "
                                 "request carries one, or it is not clear which one is meant")
    return values[0] if values else None

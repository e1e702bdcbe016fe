"""Login, logout and who-am-I."""

from __future__ import annotations

from fastapi import APIRouter, Request, Response

from backend.auth import CSRF_COOKIE, SESSION_COOKIE, AnyPrincipal, UserPrincipal, client_ip
from backend.dbdeps import DbSession
from backend.errors import UnauthenticatedError
from backend.schemas import DeviceOut, LoginIn, LoginOut, MeOut, Message, UserOut
from backend.services import accounts

router = APIRouter(prefix="/api/v1/auth", tags=["auth"])


@router.post("/login", response_model=LoginOut,
             responses={401: {"model": Message}, 429: {"model": Message}})
def login(body: LoginIn, request: Request, response: Response, db: DbSession) -> LoginOut:
    """Open a browser session: sets the HttpOnly session cookie and the CSRF cookie."""
    settings = request.app.state.settings
    try:
        result = accounts.login(db, username=body.username, password=body.password,
                                ip=client_ip(request), max_age_s=settings.session_max_age_s,
                                max_failures=settings.login_max_failures,
                                window_s=settings.login_window_s)
    except UnauthenticatedError:
        db.commit()  # keep the failure row: it feeds the throttle
        raise
    secure = settings.secure_cookies
    response.set_cookie(SESSION_COOKIE, result.session_token, max_age=settings.session_max_age_s,
                        httponly=True, samesite="lax", secure=secure, path="/")
    response.set_cookie(CSRF_COOKIE, result.csrf_token, max_age=settings.session_max_age_s,
                        httponly=False, samesite="strict", secure=secure, path="/")
    return LoginOut(user=UserOut.model_validate(result.user), csrf_token=result.csrf_token,
                    expires_at=result.expires_at)


@router.post("/logout", response_model=Message)
def logout(principal: UserPrincipal, request: Request, response: Response,
           db: DbSession) -> Message:
    """End the browser session and clear its cookies."""
    accounts.logout(db, session_token=request.cookies.get(SESSION_COOKIE, ""))
    response.delete_cookie(SESSION_COOKIE, path="/")
    response.delete_cookie(CSRF_COOKIE, path="/")
    return Message(detail="logged out")


@router.get("/me", response_model=MeOut)
def me(principal: AnyPrincipal) -> MeOut:
    """The calling user or device."""
    return MeOut(kind="user" if principal.user else "device",
                 user=UserOut.model_validate(principal.user) if principal.user else None,
                 device=DeviceOut.model_validate(principal.device) if principal.device else None)

"""The base of every error a user can fix: the runner prints its message (problem and fix) and exits 2."""


class UserFacingError(Exception):
    pass

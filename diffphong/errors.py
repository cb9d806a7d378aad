"""The project's own error type: every bad input is reported through it."""


class DiffphongError(ValueError):
    """Bad input: a scene, mesh or image file, a field, a value, a command-line option.

    The message names the file (where there is one), the field, the bad value and what is
    allowed, e.g. ``scene.json: camera.fov_y_deg: 190.0 is outside (0, 180)``.
    """

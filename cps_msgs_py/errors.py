"""The one shape of every bad-input error in the project: a ValueError that names the field
and its value. Subclasses only choose how the message reads (`template`). No rclpy."""


class FieldError(ValueError):
    """Bad input; `.field` and `.value` say which and what, the message says why."""

    template = 'invalid {field!r} = {value!r}: {reason}'

    def __init__(self, field_name: str, value, reason: str):
        self.field = field_name
        self.value = value
        self.reason = reason
        super().__init__(self.template.format(field=field_name, value=value, reason=reason))

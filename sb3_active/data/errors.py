"""The one exception type of the data layer."""


class DatasetError(ValueError):
    """A dataset cannot be used as asked; the message names the dataset, the cause and the fix."""

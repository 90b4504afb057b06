"""The one error of the learner."""


class LearningError(RuntimeError):
    """Learning cannot go on (a NaN, nothing left to learn from); theta was not changed."""


# ----------------------------------------------------------------------------- exploration

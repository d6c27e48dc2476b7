"""DreamGen's comparison branch: an inverse dynamics model that pseudo-labels synthetic videos."""

LABELS = ("chunk", "state")  # igm.labels: where a labelled video's hand actions come from (`label.label_video`)

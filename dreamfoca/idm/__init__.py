"""DreamGen's comparison branch: an inverse dynamics model that pseudo-labels synthetic videos."""

# igm.labels: where a labelled video's hand actions come from, and when its gripper closes (`label.label_video`)
LABELS = ("chunk", "state", "grasp")

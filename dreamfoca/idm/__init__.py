"""DreamGen's comparison branch: an inverse dynamics model that pseudo-labels synthetic videos."""

# where a labelled video's hand actions come from, and when its gripper closes: read from its frames alone
# (`label.label_video`), or with `plan` the hand path the video was made from (`label.planned_labels`)
LABELS = ("chunk", "state", "grasp")
PLAN = "plan"
IGM_LABELS = (*LABELS, PLAN)  # igm.labels

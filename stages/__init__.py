"""One module per pipeline stage; importing this package registers every implemented stage."""

from stages import ablate, annotate, demos, evaluate, finetune_video, idm, play, policy, pretrain, synthesize  # noqa: F401

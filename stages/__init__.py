"""One module per pipeline stage; importing this package registers every implemented stage."""

from stages import annotate, demos, finetune_video, play, pretrain, synthesize  # noqa: F401

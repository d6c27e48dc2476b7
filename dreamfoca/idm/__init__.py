"""DreamGen's comparison branch: an inverse dynamics model that pseudo-labels synthetic videos."""

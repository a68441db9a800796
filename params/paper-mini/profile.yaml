# paper-mini extends paper: each of its files holds what differs.
extends: paper

# ci extends default: each of its files holds what differs.
extends: default

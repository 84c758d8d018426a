"""slotmim-study: the study as one command (data x method x scale -> cells -> report). The top of the stack: it
may import builders, slotmim, evals and slotmim_core; nothing imports it."""

"""The ARMM navigation daemon: composes drivers and planner, owns the tasks, the state and the API."""

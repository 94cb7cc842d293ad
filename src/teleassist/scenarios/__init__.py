"""Scenarios: tasks from ``tasks/*.toml`` (scene sampling, scripted demonstrations, success)."""

from .task import Keyframes, Scene, Task, TaskDemonstration, list_tasks, load_task, tasks_dir

__all__ = ["Keyframes", "Scene", "Task", "TaskDemonstration", "list_tasks", "load_task", "tasks_dir"]

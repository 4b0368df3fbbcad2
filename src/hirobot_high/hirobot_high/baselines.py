"""Baseline high levels behind the same ``decide(image, turns) -> Decision`` interface as the VLM.

ZeroShotHighLevel is the analog of the paper's GPT-4o high level: no training on this robot, given
the task (the conversation) and the list of skills, it chooses one. Here the shipped language model is
all-MiniLM-L6-v2, so "choosing" is ranking the skills by similarity to what the user said, skipping
commands already carried out. It does not look at the images (neither could the paper's baseline
act on them reliably: it was its main failure).
"""

from __future__ import annotations

import time

import torch

from .policy import Decision


class ZeroShotHighLevel:
    def __init__(self, skills: list[str], threads: int = 1):
        from .data import encoder

        if threads:
            torch.set_num_threads(threads)
        self.skills = list(skills)
        self.encoder = encoder()
        self.skill_vectors = self.encoder(self.skills)

    def decide(self, image, turns: list, on_command=None, state=None, holding=None) -> Decision:
        """As HighLevelRunner.decide; the image, the joint state and the gripper are not looked at (the
        paper's GPT-4o baseline chose from the skill list by the words alone)."""
        t0 = time.perf_counter()
        said = " ".join(text for who, text in turns if who == "user") or "help"
        done = {text for who, text in turns if who == "command"}
        query = self.encoder([f"The user asks: {said}. The robot's next step is to"])[0]
        scores = self.skill_vectors @ query
        for i, skill in enumerate(self.skills):
            if skill in done and skill != "go back to home position":
                scores[i] = -1.0
        command = self.skills[int(scores.argmax())]
        dt = time.perf_counter() - t0
        if on_command is not None:
            on_command(command)
        return Decision(command, "", dt, dt, dt, 0, 0)

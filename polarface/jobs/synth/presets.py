"""The synthetic capture presets (`polarface synth --preset`): what each writes, and the one sentence that
says so (the command's help is made from it, so the two cannot drift apart). Light: no torch, for `--help`."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class SynthPreset:
    name: str
    texture_resolution: int
    mesh_resolution: int
    photos: int  # training photos per polarization
    videos: int  # video frames per polarization (all training)
    photo_size: tuple[int, int]
    video_size: tuple[int, int]
    val_views: int  # co-located held-out photos per polarization
    novel_light_views: int  # held-out photos per polarization lit from away from the camera
    cost: str = ""  # how long / how large, in words, for the help

    @property
    def photos_written(self) -> int:
        """Photos per polarization, the held-out ones included (`shot_list`)."""
        return self.photos + self.val_views + self.novel_light_views

    def describe(self) -> str:
        """What the preset writes, e.g. '19 photos 384x216 (3 held out) + 16 video frames 192x108 per
        polarization, 256² textures, seconds'."""
        (pw, ph), (vw, vh) = self.photo_size, self.video_size
        text = (f"{self.photos_written} photos {pw}x{ph} ({self.val_views + self.novel_light_views} held out) + "
                f"{self.videos} video frames {vw}x{vh} per polarization, {self.texture_resolution}² textures")
        return text + (f", {self.cost}" if self.cost else "")


PRESETS = {
    "tiny": SynthPreset("tiny", 256, 64, 16, 16, (384, 216), (192, 108), 2, 1, "seconds"),
    "small": SynthPreset("small", 1024, 128, 16, 48, (1280, 720), (640, 360), 3, 1),
    "paper": SynthPreset("paper", 4096, 256, 35, 210, (3840, 2160), (1920, 1080), 3, 2, "many GB"),
}

"""The stage configs one scene is made from, shared by the schemas of the jobs that make scenes
(forge-generate, forge-preview): each field is a Hydra config group of its own."""
from dataclasses import dataclass, field

from factory.cameras import CameraConfig
from factory.deform import DeformConfig
from factory.objects.sets import ObjectsConfig
from factory.render import RenderConfig
from factory.scene import SceneConfig


@dataclass
class SceneStages:
    objects: ObjectsConfig = field(default_factory=ObjectsConfig)
    deform: DeformConfig = field(default_factory=DeformConfig)
    scene: SceneConfig = field(default_factory=SceneConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

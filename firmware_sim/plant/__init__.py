"""The SPM plant model: pure coefficient maths (`params`), the compiled step (`kernel`) and
its stateful wrapper (`model`)."""

from firmware_sim.plant.model import Plant, PlantOutput
from firmware_sim.plant.params import SITES, PlantParams, contact_constant, plant_params

__all__ = ["SITES", "Plant", "PlantOutput", "PlantParams", "contact_constant", "plant_params"]

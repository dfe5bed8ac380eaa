"""The four nuPlan map locations, the three the synthetic logs drive in, and the projected CRS
(UTM zone) of each with a base position in it."""

from __future__ import annotations

from typing import Dict, Tuple

NUPLAN_MAP_LOCATIONS: Tuple[str, ...] = ("sg-one-north", "us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
DRIVING_LOCATIONS: Tuple[str, ...] = ("us-ma-boston", "us-nv-las-vegas-strip", "us-pa-pittsburgh-hazelwood")
# projected CRS (UTM zone of the city, as nuPlan uses) and a plausible base position in it
LOCATION_CRS: Dict[str, Tuple[str, float, float]] = {
    "sg-one-north": ("EPSG:32648", 365_000.0, 143_000.0),
    "us-ma-boston": ("EPSG:32619", 330_000.0, 4_689_000.0),
    "us-nv-las-vegas-strip": ("EPSG:32611", 664_000.0, 3_996_000.0),
    "us-pa-pittsburgh-hazelwood": ("EPSG:32617", 587_000.0, 4_474_000.0),
}

"""Auto-labelling: the seven affordances of a view from OSM, its position and heading."""

from afford.label.affordances import AFFORDANCES, BY_NAME, TASK_NAMES, Affordance, parse_tasks
from afford.label.labeller import LABEL_COLUMNS, LabelConfig, label_views, summarize
from afford.label.regions import RegionalNetworks, label_views_in_map

__all__ = [
    "AFFORDANCES",
    "BY_NAME",
    "LABEL_COLUMNS",
    "TASK_NAMES",
    "Affordance",
    "RegionalNetworks",
    "LabelConfig",
    "label_views",
    "label_views_in_map",
    "parse_tasks",
    "summarize",
]

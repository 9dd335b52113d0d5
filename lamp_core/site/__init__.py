"""Multi-floor sites: the site file, the graph joined across levels, the cross-level query.

A **site file** (``lamp-site/1``, YAML or JSON; YAML is read with duplicate keys refused)
declares a site's levels and the transitions between them. Its shape follows Open-RMF's
building map (``levels`` by name with an ``elevation``; lifts list the levels they serve
and a door on each; all levels share one x-y origin), in metres and radians (REP 103)::

    format: lamp-site/1
    site: sim-building
    robot_speed_mps: 1.0          # converts a lift ride's seconds into metres of route cost
    levels:
      L1: {elevation: 0.0, bundle: bundles/L1}   # bundle: optional, relative to this file
      L2: {elevation: 4.0, bundle: bundles/L2}
    lifts:
      - id: LIFT-1
        levels: [L1, L2]          # the levels served
        doors:                    # the door on each served level: a base_link pose in map
          L1: {x: 3.0, y: 3.0, yaw: 0.0}
          L2: {x: 3.0, y: 3.0, yaw: 0.0}
        time_s: 30.0              # one ride: waiting, doors, acceleration
        travel_s_per_m: 1.0       # plus this many seconds per metre of elevation change
    stairs:
      - id: STAIR-1
        type: stairs              # stairs | ramp
        ends:
          - {level: L1, x: 54.0, y: 54.0, yaw: 0.0}
          - {level: L2, x: 54.0, y: 54.0, yaw: 0.0}
        length_m: 10.0            # walked length from end to end
        robot_usable: true        # false: no robot ever uses it

Lift and stair ids are unique across the file. **Stairs** are used by a route only when the
query (or fleet) sets ``allow_stairs`` (default false, most robots cannot climb them);
**ramps** are used whenever ``robot_usable``. Every error names the file, the entry
(``lifts[0] 'LIFT-1'``) and the field (``doors.L9``) — :class:`SiteError`.

The **joined graph** (:class:`JoinedGraph`) concatenates each level's sampled graph (edge
costs: traversed metres) and adds one node per lift door and stair end, linked to the
nearest graph node of its level (cost: the horizontal distance); the doors of one lift are
linked pairwise (cost: the ride's seconds times ``robot_speed_mps``), the two ends of a
stair or ramp by its ``length_m``. A door farther than ``max_door_offset_m`` from every
node of its level is *off the map* (an error at load).

A **site query** (:class:`Site.query`) scores the goal embedding on every level (one
encoder for the whole site, checked at load), takes the level whose best coarse score
(nodes at the rig's headings and edge support points, as the level's planner scores them)
is highest, and routes from the start on the joined graph. The answer has one **leg** per
level driven (its coarse path; the goal level's leg also its fine path) and the
**transitions** between legs (``{type: "lift", id, from_level, to_level}``). On the goal
level the level's own :class:`~lamp_core.planner.Planner` answers from the arrival door,
so the last leg is exactly a single-level query; a query whose goal is on its start level
is exactly the single-level query.
"""

from .joined import JoinedGraph, Portal
from .site import Leg, Site, SiteQueryResult, Transition, build_site, load_site
from .spec import (SITE_FILE_NAMES, SITE_FORMAT, TRANSITION_TYPES, DoorPose, Lift, SiteConfig, SiteError, SiteLevel,
                   SiteSpec, Stair, find_site_file, load_site_file, parse_site, read_site_text, write_site_file)

__all__ = ["JoinedGraph", "Portal", "Leg", "Site", "SiteQueryResult", "Transition", "build_site", "load_site",
           "SITE_FILE_NAMES", "SITE_FORMAT", "TRANSITION_TYPES", "DoorPose", "Lift", "SiteConfig", "SiteError",
           "SiteLevel", "SiteSpec", "Stair", "find_site_file", "load_site_file", "parse_site", "read_site_text",
           "write_site_file"]

"""The simulator's two vocabularies: how the benchmark's queries are phrased.

* ``tuning`` (the default): the catalogue's own query phrasings (:attr:`Category.queries`),
  the ones every default of this project was chosen on.
* ``heldout``: a second phrasing set, written once before anything was run on it and never
  changed after looking at a result: **different words for the same categories**
  (:data:`HELDOUT_QUERIES`, two phrasings per catalogue category), plus categories that are
  never in the tuning catalogue (:data:`HELDOUT_CATEGORIES`: their own sensor descriptions
  and held-out phrasings), which a held-out site also places (:func:`heldout_swaps`).

Only the *queries* change. The semantic camera still describes every object by its sensor
description (:attr:`Category.description`), which no query of either set repeats: a query
is how a person would ask, the description is what the sensor "sees".
"""

from __future__ import annotations

from dataclasses import replace

from .catalogue import CATALOGUE, Category, _c

VOCABULARIES = ("tuning", "heldout")
"""The phrasing sets :class:`lamp_core.sim.SimConfig.vocabulary` can name."""

HELDOUT_QUERIES: dict[str, tuple[str, ...]] = {
    # ---- large
    "bus_shelter": ("covered spot to catch a coach", "transit waiting booth"),
    "fountain": ("spouting basin", "place where water shoots up"),
    "delivery_truck": ("courier's van", "goods wagon at the kerb"),
    "statue": ("bronze figure", "memorial figure on a plinth"),
    "newspaper_kiosk": ("booth that sells the daily papers", "press stall"),
    "oak_tree": ("large leafy oak", "old broad tree"),
    "food_truck": ("meal wagon", "mobile kitchen selling snacks"),
    "phone_booth": ("telephone kiosk", "booth for making a call"),
    "shipping_container": ("steel cargo crate", "intermodal box"),
    "sedan_car": ("four-door saloon", "passenger vehicle at the roadside"),
    "city_bus": ("municipal omnibus", "double-length transit vehicle"),
    "gazebo": ("garden belvedere", "open-sided summerhouse"),
    "flagpole": ("pole with a banner on top", "standard flying high"),
    "dumpster": ("industrial trash bin", "refuse container for a building"),
    "vending_machine": ("coin-op drinks dispenser", "automatic snack seller"),
    "ice_cream_cart": ("frozen dessert stand", "place selling cones and sorbet"),
    "info_board": ("visitor orientation sign", "you-are-here board"),
    "ev_charger": ("plug-in point for battery cars", "electric vehicle power post"),
    "atm": ("cash machine", "bank teller terminal"),
    "playground_slide": ("children's chute", "play equipment to slide down"),
    "forklift": ("pallet truck with prongs", "fork truck"),
    "excavator": ("mechanical shovel", "earth-moving machine"),
    "picnic_table": ("al fresco eating spot", "bench table in the open air"),
    "portable_toilet": ("chemical loo", "temporary WC"),
    "pallet_stack": ("heap of wooden skids", "stacked loading pallets"),
    "tractor": ("farmer's tractor", "tilling machine"),
    "bike_shed": ("cycle shelter", "bicycle rack under a roof"),
    "stage": ("bandstand for performers", "platform for live music"),
    "ambulance": ("rescue vehicle for the injured", "hospital transport van"),
    "fire_truck": ("firefighters' engine", "ladder truck"),
    "recycling_station": ("bottle bank", "bins for sorting waste"),
    "motorboat_trailer": ("speedboat on wheels", "dinghy being towed"),
    # ---- small
    "fire_extinguisher": ("flame suppressor canister", "device for dousing flames"),
    "trash_bin": ("waste basket", "litter receptacle"),
    "bicycle": ("pedal cycle", "two-wheeler"),
    "traffic_cone": ("witch's hat on the road", "orange pylon"),
    "mailbox": ("letter drop", "mail collection box"),
    "fire_hydrant": ("standpipe for the fire brigade", "hydrant"),
    "parking_meter": ("pay-and-display post", "meter for parked cars"),
    "potted_plant": ("houseplant in a container", "flowerpot"),
    "bench": ("public seating", "park settee"),
    "street_lamp": ("light on a pole by the road", "lighting column"),
    "stop_sign": ("red halt sign", "octagon road sign"),
    "shopping_cart": ("store basket on wheels", "trolley from the shop"),
    "suitcase": ("wheeled luggage", "piece of baggage"),
    "backpack": ("knapsack", "daypack"),
    "skateboard": ("deck with wheels", "skater's board"),
    "wheelchair": ("wheeled seat for someone who cannot walk", "invalid carriage"),
    "e_scooter": ("scooter with a battery", "motorised scooter for hire"),
    "drinking_fountain": ("water fountain for drinking", "tap to quench thirst"),
    "bollard": ("short steel post", "vehicle barrier post"),
    "first_aid_box": ("first-aid kit", "emergency medical case"),
    "defibrillator": ("heart shock device", "cardiac emergency kit"),
    "sandwich_board": ("pavement sign", "folding advert board"),
    "toolbox": ("tool chest", "mechanic's case"),
    "guitar_case": ("case for a guitar", "instrument carrying box"),
    "soccer_ball": ("ball for a kickabout", "round ball for a match"),
    "doghouse": ("dog kennel", "hutch for a hound"),
    "gas_cylinder": ("gas canister", "pressurised tank"),
    "traffic_light": ("traffic signal", "red amber green lights"),
    "birdbath": ("basin for birds to bathe", "garden bird pool"),
    "lawn_mower": ("mower", "turf trimmer"),
    "wheelbarrow": ("one-wheeled barrow", "cart for garden soil"),
    "stepladder": ("folding ladder", "A-frame ladder"),
    "fruit_crate": ("apple box", "produce box"),
}
"""Two held-out phrasings per catalogue category: other words for the same thing."""

HELDOUT_CATEGORIES: tuple[Category, ...] = (
    # ---- large (>= 1 m^3); never in the tuning catalogue
    _c("market_stall", "large", (3.5, 2.2, 2.6), "a market stall with a striped awning over crates of vegetables",
       "farmers' market booth", "where can I buy fresh produce"),
    _c("camper_van", "large", (5.5, 2.1, 2.8), "a cream camper van with curtains drawn in its windows",
       "motorhome", "RV that someone sleeps in"),
    _c("hay_bales", "large", (3.0, 1.5, 1.5), "a stack of round golden hay bales",
       "bundles of dried grass for livestock", "straw rolls"),
    _c("horse_trailer", "large", (4.5, 2.0, 2.5), "a grey horse trailer with a drop-down ramp",
       "horsebox", "trailer for carrying ponies"),
    # ---- small (< 1 m^3)
    _c("baby_stroller", "small", (0.9, 0.6, 1.1), "an empty baby stroller with a folded canopy",
       "pram", "pushchair for an infant"),
    _c("sightseeing_telescope", "small", (0.6, 0.6, 1.4), "a coin-operated sightseeing telescope on a post",
       "binoculars for tourists", "scenic viewer"),
    _c("sandbag_wall", "small", (1.2, 0.6, 0.5), "a low wall of stacked sandbags",
       "flood defence", "sacks piled up against flooding"),
    _c("hose_reel", "small", (0.6, 0.4, 0.7), "a green garden hose wound on a reel",
       "hosepipe", "watering pipe on a drum"),
)
"""Categories a held-out site places that the tuning catalogue never had (sensor description
and held-out phrasings of their own)."""

HELDOUT_SWAPS_MAX = 4
"""Most placed categories of each size class a held-out site replaces by new ones."""


def heldout_swaps(n: int) -> int:
    """How many of a size class's ``n`` placed categories a held-out site replaces by
    :data:`HELDOUT_CATEGORIES` of that class: a quarter (at least one where any are placed),
    at most :data:`HELDOUT_SWAPS_MAX`."""
    return 0 if n <= 0 else min(HELDOUT_SWAPS_MAX, max(1, round(n / 4)))


def rephrase(cat: Category, vocabulary: str) -> Category:
    """``cat`` with the query phrasings of ``vocabulary`` (new categories have only held-out ones)."""
    if vocabulary == "tuning" or cat.name not in HELDOUT_QUERIES:
        return cat
    return replace(cat, queries=HELDOUT_QUERIES[cat.name])


def vocabulary_catalogue(vocabulary: str) -> tuple[Category, ...]:
    """Every category a site of ``vocabulary`` can hold, phrased in it: the catalogue (and,
    held out, the new categories)."""
    if vocabulary == "tuning":
        return CATALOGUE
    return tuple(rephrase(c, vocabulary) for c in CATALOGUE) + HELDOUT_CATEGORIES

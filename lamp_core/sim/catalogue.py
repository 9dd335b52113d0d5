"""The simulator's catalogue: the kinds of object it places and the backgrounds the
semantic camera can report (grounds, facades)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Category:
    """One kind of object the simulator can place."""

    name: str
    """Identifier, e.g. ``fire_extinguisher``."""
    size_class: str
    """``large`` (bounding box ≥ 1 m³) or ``small`` (< 1 m³)."""
    size: tuple[float, float, float]
    """Bounding box (long side, short side, height) in metres."""
    description: str
    """What the semantic camera "sees" (embedded as the object's appearance)."""
    queries: tuple[str, ...]
    """How a user might ask for it; each differs from ``description``."""

    @property
    def volume(self) -> float:
        return float(self.size[0] * self.size[1] * self.size[2])


def _c(name: str, cls: str, size: tuple[float, float, float], desc: str, *queries: str) -> Category:
    return Category(name, cls, size, desc, tuple(queries))


CATALOGUE: tuple[Category, ...] = (
    # ---- large (>= 1 m^3)
    _c("bus_shelter", "large", (4.0, 1.6, 2.6), "a glass bus shelter with a bench and a printed timetable",
       "where can I wait for the bus", "bus stop"),
    _c("fountain", "large", (4.0, 4.0, 2.2), "a stone fountain spraying water into a round basin",
       "the water feature", "fountain in the square"),
    _c("delivery_truck", "large", (7.0, 2.5, 3.3), "a white box truck parked at the curb",
       "the parked lorry", "delivery vehicle"),
    _c("statue", "large", (1.6, 1.6, 3.5), "a bronze statue of a man standing on a stone pedestal",
       "the monument", "sculpture of a person"),
    _c("newspaper_kiosk", "large", (3.0, 2.4, 2.8), "a small kiosk selling newspapers, magazines and sweets",
       "where can I buy a magazine", "news stand"),
    _c("oak_tree", "large", (4.0, 4.0, 8.0), "a large oak tree with a wide green canopy",
       "the big shady tree", "a tree with lots of leaves"),
    _c("food_truck", "large", (6.0, 2.4, 3.0), "a colourful food truck with an open serving hatch",
       "somewhere to buy lunch", "street food van"),
    _c("phone_booth", "large", (1.1, 1.1, 2.4), "a red telephone booth with glass panels",
       "public payphone", "call box"),
    _c("shipping_container", "large", (6.1, 2.4, 2.6), "a rusty blue steel shipping container",
       "cargo box", "freight container"),
    _c("sedan_car", "large", (4.6, 1.8, 1.5), "a silver sedan car parked by the road",
       "a parked automobile", "somebody's car"),
    _c("city_bus", "large", (12.0, 2.5, 3.2), "a long city bus parked with its doors closed",
       "public transport coach", "the bus"),
    _c("gazebo", "large", (4.0, 4.0, 3.5), "a white wooden gazebo with a pointed roof",
       "pavilion in the park", "covered garden structure"),
    _c("flagpole", "large", (0.8, 0.8, 10.0), "a tall flagpole flying a large flag",
       "where is the flag", "flag mast"),
    _c("dumpster", "large", (2.0, 1.5, 1.4), "a green metal dumpster full of garbage bags",
       "large waste container", "skip for rubbish"),
    _c("vending_machine", "large", (1.0, 0.9, 1.9), "a vending machine stocked with soda cans and snacks",
       "where can I get a cold drink", "snack machine"),
    _c("ice_cream_cart", "large", (1.6, 0.9, 2.0), "an ice cream cart under a striped umbrella",
       "where can I buy gelato", "ice cream seller"),
    _c("info_board", "large", (2.0, 0.5, 2.3), "a large map of the campus on an information board",
       "site directory", "where can I see a map of the area"),
    _c("ev_charger", "large", (1.2, 0.7, 2.0), "an electric car charging station with a coiled cable",
       "place to charge an electric vehicle", "EV charger"),
    _c("atm", "large", (1.0, 0.9, 2.1), "an ATM kiosk with a screen and a keypad",
       "where can I withdraw money", "cash point"),
    _c("playground_slide", "large", (4.0, 1.5, 2.5), "a bright plastic slide on a children's playground",
       "kids play area", "playground"),
    _c("forklift", "large", (3.0, 1.2, 2.1), "a yellow forklift parked with its forks lowered",
       "lift truck for pallets", "warehouse vehicle"),
    _c("excavator", "large", (7.0, 3.0, 3.0), "a yellow excavator parked with its bucket on the ground",
       "digger", "construction machine"),
    _c("picnic_table", "large", (2.0, 1.8, 0.8), "a wooden picnic table with attached benches",
       "somewhere to eat outside", "outdoor dining table"),
    _c("portable_toilet", "large", (1.2, 1.2, 2.3), "a blue portable toilet cabin",
       "restroom", "porta-potty"),
    _c("pallet_stack", "large", (1.2, 1.0, 1.5), "a tall stack of wooden pallets",
       "pile of pallets", "wooden shipping platforms"),
    _c("tractor", "large", (3.6, 2.0, 2.8), "a green farm tractor with big rear wheels",
       "agricultural vehicle", "farm machine"),
    _c("bike_shed", "large", (5.0, 2.0, 2.2), "a roofed shelter with rows of parked bicycles",
       "covered bike parking", "where can I leave my bike"),
    _c("stage", "large", (6.0, 4.0, 3.0), "an outdoor concert stage with loudspeakers and lights",
       "where is the concert", "performance platform"),
    _c("ambulance", "large", (6.0, 2.3, 2.8), "a white ambulance with red stripes parked",
       "emergency medical vehicle", "paramedic van"),
    _c("fire_truck", "large", (9.0, 2.5, 3.2), "a red fire engine with a folded ladder on its roof",
       "fire brigade vehicle", "fire appliance"),
    _c("recycling_station", "large", (4.0, 1.2, 1.6),
       "a row of colourful recycling containers for glass and paper",
       "where do I recycle bottles", "recycling point"),
    _c("motorboat_trailer", "large", (6.0, 2.2, 2.5), "a small motorboat sitting on a road trailer",
       "a boat", "vessel parked on land"),
    # ---- small (< 1 m^3)
    _c("fire_extinguisher", "small", (0.25, 0.25, 0.6), "a red fire extinguisher on a metal stand",
       "where can I find something to put out a fire", "fire extinguisher"),
    _c("trash_bin", "small", (0.6, 0.6, 1.0), "a grey metal litter bin",
       "where can I throw away my rubbish", "garbage can"),
    _c("bicycle", "small", (1.7, 0.5, 1.0), "a bicycle leaning on its kickstand",
       "a bike", "a push bike to ride"),
    _c("traffic_cone", "small", (0.4, 0.4, 0.7), "an orange traffic cone with reflective stripes",
       "road marker pylon", "safety cone"),
    _c("mailbox", "small", (0.5, 0.5, 1.3), "a blue postal mailbox on the sidewalk",
       "where can I post a letter", "post box"),
    _c("fire_hydrant", "small", (0.4, 0.4, 0.8), "a red fire hydrant at the curb",
       "water outlet for firefighters", "fire plug"),
    _c("parking_meter", "small", (0.3, 0.3, 1.4), "a coin-operated parking meter on a pole",
       "where do I pay for parking", "parking ticket machine"),
    _c("potted_plant", "small", (0.6, 0.6, 1.0), "a terracotta pot holding a leafy green plant",
       "a plant in a planter", "potted greenery"),
    _c("bench", "small", (1.8, 0.6, 0.8), "a wooden park bench with iron armrests",
       "somewhere to sit down", "a seat"),
    _c("street_lamp", "small", (0.3, 0.3, 5.0), "a black cast-iron street lamp",
       "lamp post", "streetlight"),
    _c("stop_sign", "small", (0.75, 0.1, 2.2), "a red octagonal stop sign on a pole",
       "traffic sign telling drivers to halt", "stop sign"),
    _c("shopping_cart", "small", (0.9, 0.6, 1.0), "an abandoned metal shopping cart",
       "supermarket trolley", "grocery cart"),
    _c("suitcase", "small", (0.5, 0.3, 0.7), "a black rolling suitcase standing on the ground",
       "lost luggage", "travel bag"),
    _c("backpack", "small", (0.35, 0.25, 0.5), "a blue backpack lying on the pavement",
       "someone's rucksack", "school bag"),
    _c("skateboard", "small", (0.8, 0.25, 0.12), "a skateboard with green wheels",
       "board for skating", "skate deck"),
    _c("wheelchair", "small", (1.1, 0.65, 0.95), "an empty wheelchair",
       "mobility chair", "chair with wheels for disabled people"),
    _c("e_scooter", "small", (1.1, 0.45, 1.1), "an electric kick scooter parked on its stand",
       "e-scooter", "rental scooter"),
    _c("drinking_fountain", "small", (0.5, 0.5, 1.0), "a stainless steel drinking fountain",
       "where can I get a drink of water", "water bubbler"),
    _c("bollard", "small", (0.3, 0.3, 1.0), "a yellow steel bollard",
       "short post that blocks cars", "traffic post"),
    _c("first_aid_box", "small", (0.4, 0.3, 1.2), "a green first aid box mounted on a post",
       "medical supplies", "where can I find bandages"),
    _c("defibrillator", "small", (0.5, 0.3, 1.5), "a public defibrillator cabinet marked with a heart symbol",
       "AED", "device to restart a heart"),
    _c("sandwich_board", "small", (0.6, 0.5, 1.0), "a chalkboard sandwich sign advertising coffee",
       "cafe advertisement", "A-frame sign"),
    _c("toolbox", "small", (0.5, 0.25, 0.3), "a red metal toolbox",
       "tool kit", "box of wrenches and screwdrivers"),
    _c("guitar_case", "small", (1.1, 0.4, 0.15), "a black guitar case lying on the ground",
       "musical instrument case", "someone's guitar"),
    _c("soccer_ball", "small", (0.22, 0.22, 0.22), "a black and white soccer ball on the ground",
       "football", "a ball to kick"),
    _c("doghouse", "small", (1.0, 0.8, 0.9), "a small wooden doghouse",
       "shelter for a pet dog", "kennel"),
    _c("gas_cylinder", "small", (0.35, 0.35, 1.2), "a tall blue gas cylinder",
       "propane tank", "compressed gas bottle"),
    _c("traffic_light", "small", (0.4, 0.4, 3.5), "a traffic light showing red on a pole",
       "signal at the intersection", "stoplight"),
    _c("birdbath", "small", (0.6, 0.6, 0.9), "a stone birdbath on a pedestal",
       "water bowl for birds", "bird bath"),
    _c("lawn_mower", "small", (1.0, 0.5, 1.0), "a red push lawn mower",
       "grass cutter", "machine for cutting the lawn"),
    _c("wheelbarrow", "small", (1.4, 0.6, 0.7), "a metal wheelbarrow full of soil",
       "garden cart", "barrow for carrying dirt"),
    _c("stepladder", "small", (0.8, 0.6, 1.8), "an aluminium stepladder standing open",
       "something to climb up on", "step ladder"),
    _c("fruit_crate", "small", (0.6, 0.4, 0.3), "a wooden crate of red apples",
       "box of fruit", "apples"),
)
LARGE_CATEGORIES = tuple(c for c in CATALOGUE if c.size_class == "large")
SMALL_CATEGORIES = tuple(c for c in CATALOGUE if c.size_class == "small")
MAX_HALF_DEPTH_M = max(c.size[1] for c in CATALOGUE) / 2
"""Largest half short side in the catalogue (objects stand with their long side along the road)."""

ROAD_GROUND = "an asphalt road with white lane markings"
SIDEWALK_GROUND = "a concrete sidewalk along a street"
OPEN_GROUNDS = ("a grassy lawn", "an empty parking lot with painted lines",
                "a paved plaza with square stone tiles", "a gravel yard")
FACADES = ("a red brick building facade with rows of windows", "a glass office building facade",
           "a grey concrete wall of a building", "a white stucco house wall with shuttered windows",
           "a building entrance with glass doors", "a corrugated metal warehouse wall")

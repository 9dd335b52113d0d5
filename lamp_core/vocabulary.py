"""A generic vocabulary of common object names, shipped with the code (not with any site).

The per-site "not on this map" calibration (:mod:`lamp_core.found_calibration`) encodes these
names with the site's text encoder at build time and scores each against the map: most of them
are not on any one site, so their best scores show how high an absent goal scores *on this map*.
The list is generic — the 80 COCO categories and a few hundred common indoor, street, park, work
and vehicle objects — written without reference to any simulated catalogue; some names will be
present on a given site (a bench, a tree), which the calibration tolerates by using quantiles.
"""

from __future__ import annotations

COCO = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat", "traffic light",
    "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog", "horse", "sheep", "cow",
    "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella", "handbag", "tie", "suitcase", "frisbee",
    "skis", "snowboard", "sports ball", "kite", "baseball bat", "baseball glove", "skateboard", "surfboard",
    "tennis racket", "bottle", "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple",
    "sandwich", "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote", "keyboard",
    "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book", "clock", "vase",
    "scissors", "teddy bear", "hair drier", "toothbrush",
)
"""The 80 categories of the COCO detection benchmark."""

COMMON = (
    # indoors: furniture, fittings, appliances
    "desk", "office chair", "bookshelf", "cabinet", "drawer", "wardrobe", "sofa", "armchair", "stool",
    "coffee table", "lamp", "ceiling light", "chandelier", "mirror", "curtain", "window", "door", "staircase",
    "elevator", "escalator", "carpet", "rug", "pillow", "blanket", "painting", "poster", "whiteboard",
    "blackboard", "projector", "screen", "monitor", "printer", "photocopier", "telephone", "speaker",
    "television", "radio", "fan", "air conditioner", "heater", "radiator", "washing machine", "dishwasher",
    "kettle", "coffee machine", "water dispenser", "water cooler", "blender", "stove", "cooking pot",
    "frying pan", "plate", "glass", "mug", "jar", "basket", "box", "cardboard box", "plastic bag",
    "paper bag", "shelf", "locker", "safe", "coat rack", "hanger", "shoe rack", "umbrella stand",
    "trash can", "recycling bin", "bucket", "mop", "broom", "vacuum cleaner", "ladder", "toolbox",
    "hammer", "screwdriver", "drill", "saw", "wrench", "tape measure", "light switch", "power outlet",
    "extension cord", "fuse box", "smoke detector", "sprinkler", "exit sign", "fire alarm", "fire extinguisher",
    "first aid kit", "clock tower", "calendar", "notice board", "reception desk", "counter", "cash register",
    "shopping basket", "shopping cart", "vending machine", "ticket machine", "turnstile", "piano", "guitar",
    "drum", "violin", "microphone", "camera", "tripod", "headphones", "tablet", "charger", "battery",
    "flashlight", "candle", "plant pot", "flower vase", "aquarium", "birdcage", "crib", "high chair",
    "stroller", "wheelchair", "crutches", "walking stick", "hospital bed", "stretcher", "bathtub", "shower",
    "towel", "soap dispenser", "hand dryer", "toilet paper", "sink cabinet", "laundry basket", "ironing board",
    "sewing machine", "server rack", "router", "filing cabinet", "paper shredder", "stapler", "pen", "pencil",
    "notebook", "envelope", "folder", "globe", "map", "trophy", "flag", "banner", "sign",
    # streets and public space
    "street light", "lamp post", "traffic cone", "traffic barrier", "road sign", "crosswalk", "sidewalk",
    "curb", "manhole cover", "drain grate", "bollard", "guardrail", "fence", "gate", "wall", "hedge",
    "bush", "tree", "palm tree", "pine tree", "flower bed", "lawn", "rock", "boulder", "pond", "fountain",
    "statue", "monument", "sculpture", "memorial", "bridge", "tunnel", "tower", "chimney", "antenna",
    "satellite dish", "billboard", "advertising column", "bus stop", "bus shelter", "taxi stand",
    "telephone booth", "post box", "mailbox", "newspaper stand", "kiosk", "market stall", "food stall",
    "ice cream van", "food truck", "picnic table", "park bench", "playground", "swing", "slide", "seesaw",
    "sandbox", "climbing frame", "basketball hoop", "football goal", "tennis court", "skate ramp",
    "bicycle rack", "bike lane", "scooter", "electric scooter", "motorbike", "moped", "tricycle",
    "parking lot", "parking garage", "garage door", "loading dock", "charging station", "gas pump",
    "car wash", "atm", "water fountain", "public toilet", "portable toilet", "dumpster", "skip",
    "compost bin", "litter bin", "bird bath", "bird feeder", "dog house", "kennel", "flagpole", "clock",
    "sundial", "gazebo", "pavilion", "pergola", "tent", "umbrella table", "deck chair", "hammock",
    "barbecue grill", "garden hose", "watering can", "wheelbarrow", "lawn mower", "shovel", "rake",
    "garden shed", "greenhouse", "scarecrow", "haystack", "well", "windmill", "wind turbine", "solar panel",
    "power line", "utility pole", "transformer box", "water tank", "silo", "crane", "scaffolding",
    "construction site", "cement mixer", "bulldozer", "excavator", "forklift", "tractor", "trailer",
    "shipping container", "pallet", "crate", "barrel", "oil drum", "gas cylinder", "sandbag", "tarp",
    # vehicles
    "van", "pickup truck", "delivery van", "lorry", "tanker truck", "garbage truck", "fire engine",
    "ambulance", "police car", "taxi", "limousine", "minibus", "tram", "subway train", "helicopter",
    "sailboat", "canoe", "kayak", "jet ski", "caravan", "camper van", "golf cart", "snowmobile",
    # animals and people-related
    "pigeon", "duck", "goose", "squirrel", "rabbit", "fox", "deer", "chicken", "pig", "goat",
    "child", "crowd", "police officer", "cyclist", "runner", "mannequin",
)
"""Common objects of indoor, street, park, work and vehicle scenes."""

GENERIC_VOCABULARY: tuple[str, ...] = tuple(dict.fromkeys(COCO + COMMON))
"""Every name once, in order (COCO's first)."""

"""lamp_nav2: language goals to Nav2, floor by floor (see README.md)."""

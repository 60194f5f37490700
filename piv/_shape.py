def corotating_shape(): pass
def points_to_physical(): pass
class CorotatingShape: pass

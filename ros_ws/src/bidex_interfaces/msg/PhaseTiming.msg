# Wall time spent in one phase of a grasp request.
string phase                               # e.g. "perception", "affordance", "refine", "ik", "execute"
float64 seconds

# A class and how sure the detector is of it (by convention in [0, 1]).
string class_id
float64 score
